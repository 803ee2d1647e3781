"""The classical peer: ICP with scale from the initial alignment (open3d), stage "icp".

Point-to-point ICP with ``with_scaling=True`` estimates the similarity; it runs coarse to fine
(correspondence distances ``cfg.coarse_fractions`` of the building's diagonal, then
``cfg.distance_factor`` times the building cloud's median point spacing) because the initial
alignment can be off by a few percent of the building's size. A final point-to-plane pass
(rigid, so the scale stays the one point-to-point found) polishes the pose against the as-built
normals. Source: BIM surface samples mapped by the initial matrix; target: the building cloud.

The result is stored as ``stages["icp"]`` in ``alignment.json`` (the full BIM -> SfM matrix). It is
a benchmark row: ``bim_to_sfm`` stays the one the alignment already had unless ``cfg.chain``.
"""

from __future__ import annotations

import json
import time

import numpy as np

from bim_align.align import sim3
from bim_align.align.config import IcpConfig
from bim_align.align.initial import _read_points
from bim_align.align.sampling import sample_surface
from bim_align.artifacts import AlignmentArtifact, BimArtifact, BuildingCloudArtifact
from bim_align.errors import InputError
from bim_align.run_folder import RunFolder, write_json_atomic


def median_spacing(P: np.ndarray, sample: int = 5000, seed: int = 0) -> float:
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    q = P if len(P) <= sample else P[rng.choice(len(P), sample, replace=False)]
    d, _ = cKDTree(P).query(q, k=2)
    return float(np.median(d[:, 1]))


def icp_with_scale(source: np.ndarray, target: np.ndarray, T0: np.ndarray, cfg: IcpConfig
                   ) -> tuple[np.ndarray, dict]:
    """Refine ``T0`` (source -> target similarity) by scaled point-to-point then point-to-plane ICP."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(source) < 10 or len(target) < 10:
        raise InputError(f"ICP needs at least 10 points on each side (BIM {len(source)}, as-built {len(target)})")
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(source, np.float64)))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(target, np.float64)))
    spacing = median_spacing(np.asarray(target))
    diag = float(np.linalg.norm(np.ptp(np.asarray(target), axis=0)))
    fine = cfg.distance_factor * spacing
    crit = reg.ICPConvergenceCriteria(relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.max_iterations)
    T = np.asarray(T0, dtype=np.float64)
    trace = []
    for dist in [f * diag for f in cfg.coarse_fractions if f * diag > fine] + [fine]:
        r = reg.registration_icp(src, tgt, dist, T, reg.TransformationEstimationPointToPoint(with_scaling=True), crit)
        if r.fitness > 0:
            T = np.asarray(r.transformation)
        trace.append({"method": "point_to_point_scaled", "distance": dist, "fitness": float(r.fitness),
                      "inlier_rmse": float(r.inlier_rmse), "scale": sim3.decompose_sim3(T)[0]})
    tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0 * spacing, max_nn=30))
    r = reg.registration_icp(src, tgt, fine, T, reg.TransformationEstimationPointToPlane(), crit)
    if r.fitness > 0:
        T = np.asarray(r.transformation)
    trace.append({"method": "point_to_plane", "distance": fine, "fitness": float(r.fitness),
                  "inlier_rmse": float(r.inlier_rmse), "scale": sim3.decompose_sim3(T)[0]})
    return T, {"spacing": spacing, "diagonal": diag, "passes": trace}


def run_icp(bim: BimArtifact, building: BuildingCloudArtifact, alignment: AlignmentArtifact, cfg: IcpConfig,
            run: RunFolder) -> AlignmentArtifact:
    """Stage "icp": ICP with scale from the alignment's current matrix; adds ``stages["icp"]``."""
    from bim_align.io.bim import read_bim

    t0 = time.perf_counter()
    start_key = "init" if "init" in alignment.stages else None
    T_start = np.asarray(alignment.stages[start_key] if start_key else alignment.bim_to_sfm, dtype=np.float64)
    mesh = read_bim(bim)
    B, _, _ = sample_surface(mesh.vertices, mesh.faces, cfg.n_samples, seed=0)
    A = _read_points(building)
    if len(A) > cfg.n_samples:
        A = A[np.random.default_rng(0).choice(len(A), cfg.n_samples, replace=False)]
    # ICP works on the BIM already mapped into the SfM frame (well-conditioned numbers); the
    # delta it finds is composed back onto the starting matrix.
    T_delta, info = icp_with_scale(sim3.apply(T_start, B), A, np.eye(4), cfg)
    T = T_delta @ T_start
    art = alignment.model_copy(deep=True)
    art.stages["icp"] = T.tolist()
    if cfg.chain:
        art.bim_to_sfm = T.tolist()
        art.scale = sim3.decompose_sim3(T)[0]
    art.history["icp"] = {**info, "start": start_key or "bim_to_sfm", "chained": cfg.chain,
                          "change": sim3.sim3_difference(T, T_start)}
    doc = json.loads(run.alignment_json.read_text()) if run.alignment_json.is_file() else {}
    doc.update({"bim_to_sfm": art.bim_to_sfm, "stages": {**doc.get("stages", {}), **art.stages},
                "scale": art.scale, "units": art.units or doc.get("units", {}),
                "init_candidates": doc.get("init_candidates", [c.model_dump() for c in art.init_candidates])})
    write_json_atomic(run.alignment_json, doc)
    art.run_dir = str(run.root)
    art.add_file("alignment", run.alignment_json)
    last = info["passes"][-1]
    art.summary = {**art.summary, "icp_fitness": last["fitness"], "icp_inlier_rmse": last["inlier_rmse"],
                   "icp_scale": sim3.decompose_sim3(T)[0], "icp_change_deg": art.history["icp"]["change"]["rotation_deg"]}
    art.wall_s = time.perf_counter() - t0
    return art
