"""Score a reconstruction run against a synthetic survey's ground truth (tests and benchmarks).

Everything is measured in the SfM frame after a Sim(3) fitted from SfM to ground-truth cameras
(centres and orientations), with one tolerance: ``tol_rel`` of the as-built building's bounding
box diagonal.

* dense accuracy: median distance of dense points to the true site surface;
* coverage: share of the building surface seen in the photos (ground-truth depth of pixels
  labelled "building", back-projected) that has a dense point within the tolerance;
* building precision: share of ``building.ply`` points within the tolerance of the building;
* building recall: of the visible building surface the dense cloud covers, the share the cluster
  covers too (``building_recall_points``: the same over dense points near the building mesh).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bim_align.geometry import fit_sim3_cameras, transform_points
from bim_align.io.colmap import read_sparse_model
from bim_align.reconstruct.dense import read_ply_points
from bim_align.reconstruct.quality import points_to_mesh_distance


def _mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    m = trimesh.load(str(path), force="mesh", process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def visible_building_samples(survey, per_image: int = 4000, seed: int = 0) -> np.ndarray:
    """World points of the building surface seen in the photos (from ground-truth depth and labels)."""
    rng = np.random.default_rng(seed)
    bid = survey.label_id("building")
    out = []
    for name, cam in survey.cameras.items():
        lab = survey.labels(name)
        dep = survey.depth(name)
        v, u = np.nonzero((lab == bid) & np.isfinite(dep) & (dep > 0))
        if len(u) == 0:
            continue
        pick = rng.choice(len(u), min(per_image, len(u)), replace=False)
        u, v = u[pick], v[pick]
        pix = np.stack([u + 0.5, v + 0.5, np.ones(len(u))], 1)
        Xc = (pix @ np.linalg.inv(cam.K).T) * dep[v, u, None]
        out.append((Xc - cam.t) @ cam.R)
    return np.concatenate(out) if out else np.zeros((0, 3))


def building_precision(
    run_dir: str | Path, survey, tol_rel: float = 0.005, tol_m: tuple[float, ...] = (0.10,)
) -> dict[str, float]:
    """Precision of ``dense/building.ply`` against the survey's as-built building mesh only (no labels or
    depth needed: the real facade case), at ``tol_rel`` of the building diagonal and at each ``tol_m``
    (world units, metres)."""
    run_dir = Path(run_dir)
    model = read_sparse_model(run_dir / "sfm")
    T = fit_sim3_cameras(model.cameras, survey.cameras)  # SfM -> world
    bv, bf = _mesh(survey.asbuilt_mesh_path)
    diag_w = float(np.linalg.norm(bv.max(0) - bv.min(0)))
    B, _ = read_ply_points(run_dir / "dense" / "building.ply")
    d = points_to_mesh_distance(transform_points(T, B), bv, bf)  # world units
    res = {
        "building_points": len(B),
        "tol_world": tol_rel * diag_w,
        "building_precision": float((d < tol_rel * diag_w).mean()) if len(B) else 0.0,
    }
    for t in tol_m:
        res[f"building_precision_{round(t * 100)}cm"] = float((d < t).mean()) if len(B) else 0.0
    return res


def evaluate_reconstruction(run_dir: str | Path, survey, tol_rel: float = 0.005) -> dict[str, float]:
    """Numbers of the module docstring, for a run folder with sfm/, dense/dense.ply (and building.ply)."""
    from scipy.spatial import cKDTree

    run_dir = Path(run_dir)
    model = read_sparse_model(run_dir / "sfm")
    T = fit_sim3_cameras(model.cameras, survey.cameras)  # SfM -> world
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    Tinv = np.linalg.inv(T)
    bv, bf = _mesh(survey.asbuilt_mesh_path)
    sv, sf = _mesh(survey.site_mesh_path)
    diag_w = float(np.linalg.norm(bv.max(0) - bv.min(0)))
    tol_w = tol_rel * diag_w
    # Work in the SfM frame, as the brief asks: map the true meshes in, tolerances scale by 1/s.
    bv_s, sv_s = transform_points(Tinv, bv), transform_points(Tinv, sv)
    tol = tol_w / s
    res: dict[str, float] = {
        "registered_views": len(model.cameras),
        "images": len(survey.cameras),
        "building_diag_sfm": diag_w / s,
        "tol_sfm": tol,
        "sim3_scale_world_per_sfm": s,
    }
    cam_err = [
        np.linalg.norm(transform_points(T, model.cameras[n].center) - survey.cameras[n].center)
        for n in model.cameras
        if n in survey.cameras
    ]
    res["camera_center_err_rel_diag_max"] = float(np.max(cam_err) / diag_w)

    P, _ = read_ply_points(run_dir / "dense" / "dense.ply")
    d_site = points_to_mesh_distance(P, sv_s, sf)
    d_bld = points_to_mesh_distance(P, bv_s, bf)
    res["dense_points"] = len(P)
    res["dense_median_dist_rel_diag"] = float(np.median(d_site) * s / diag_w)
    res["dense_building_median_dist_rel_diag"] = (
        float(np.median(d_bld[d_bld < 5 * tol]) * s / diag_w) if np.any(d_bld < 5 * tol) else float("inf")
    )
    res["dense_inlier_fraction"] = float((d_site < tol).mean())
    vis = transform_points(Tinv, visible_building_samples(survey))
    tree = cKDTree(P)
    dv, _ = tree.query(vis, k=1)
    res["coverage"] = float((dv < tol).mean())

    bp = run_dir / "dense" / "building.ply"
    if bp.is_file():
        B, _ = read_ply_points(bp)
        db = points_to_mesh_distance(B, bv_s, bf)
        res["building_points"] = len(B)
        res["building_precision"] = float((db < tol).mean())
        res["building_precision_10cm"] = float((db * s < 0.10).mean())  # world units are metres
        # Recall over the building surface the photos show (pixels labelled "building"): of the
        # samples the dense cloud captured, the share the cluster kept. Ground points beside the
        # wall base are near the building mesh too but are ground (labelled so): they do not count.
        tree_b = cKDTree(B)
        covered = dv < tol
        db_vis, _ = tree_b.query(vis[covered], k=1)
        res["building_recall"] = float((db_vis < tol).mean()) if covered.any() else 0.0
        # The point-based variant (dense points within tol of the building mesh, ground-contact
        # points included), for reference.
        on_bld = d_bld < tol
        dk, _ = tree_b.query(P[on_bld], k=1)
        res["building_recall_points"] = float((dk < tol).mean()) if on_bld.any() else 0.0
    return res
