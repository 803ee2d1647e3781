"""The classical peer: ICP with scale from the initial alignment (open3d), stage "icp".

Point-to-point ICP with ``with_scaling=True`` estimates the similarity (registering the cloud onto
the BIM samples already mapped into the SfM frame, then inverting; see ``icp_with_scale``); coarse to fine
(correspondence distances ``cfg.coarse_fractions`` of the building's diagonal, then
``cfg.distance_factor`` times the building cloud's median point spacing) because the initial
alignment can be off by a few percent of the building's size. A final point-to-plane pass
(rigid, so the scale stays the one point-to-point found) polishes the pose against the BIM's
exact face normals.

The result is stored as ``stages["icp"]`` in ``alignment.json`` (the full BIM -> SfM matrix). It is
a benchmark row: ``bim_to_sfm`` stays the one the alignment already had unless ``cfg.chain``.
"""

from __future__ import annotations

import time

import numpy as np

from bim_align.align import sim3
from bim_align.align.alignment_file import write_alignment
from bim_align.align.config import IcpConfig
from bim_align.align.sampling import sample_surface
from bim_align.artifacts import AlignmentArtifact, BimArtifact, BuildingCloudArtifact
from bim_align.errors import InputError
from bim_align.geometry import median_spacing
from bim_align.run_folder import RunFolder


def icp_with_scale(
    source: np.ndarray,
    target: np.ndarray,
    T0: np.ndarray,
    cfg: IcpConfig,
    source_normals: np.ndarray | None = None,
    spacing: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Refine ``T0`` (BIM samples ``source`` -> as-built ``target`` similarity): scaled point-to-point, then point-to-plane.

    The registration runs from the as-built cloud *to* the BIM samples and is inverted at the
    end: every as-built point has a counterpart on the BIM, while much of the BIM (undersides,
    inner slabs, hidden faces) has none in a photogrammetric cloud, so the BIM -> cloud direction
    drags the model towards wrong matches. With ``source_normals`` (the BIM's exact face normals)
    the point-to-plane pass uses them; otherwise they are estimated. ``spacing`` (the target's median
    point spacing) saves recomputing it when many starts share one target.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    if len(source) < 10 or len(target) < 10:
        raise InputError(
            f"ICP needs at least 10 points on each side (BIM {len(source)}, as-built {len(target)})"
        )
    B = sim3.apply(T0, np.asarray(source, np.float64))  # BIM samples in the SfM frame
    A = np.asarray(target, np.float64)
    bim_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(B))
    asb_pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A))
    spacing = median_spacing(A, sample=5000) if spacing is None else float(spacing)
    diag = float(np.linalg.norm(np.ptp(A, axis=0)))
    fine = cfg.distance_factor * spacing
    crit = reg.ICPConvergenceCriteria(
        relative_fitness=1e-7, relative_rmse=1e-7, max_iteration=cfg.max_iterations
    )
    M = np.eye(4)  # as-built -> BIM-in-SfM-frame correction
    trace = []
    for dist in [f * diag for f in cfg.coarse_fractions if f * diag > fine] + [fine]:
        r = reg.registration_icp(
            asb_pc, bim_pc, dist, M, reg.TransformationEstimationPointToPoint(with_scaling=True), crit
        )
        if r.fitness > 0:
            M = np.asarray(r.transformation)
        trace.append(
            {
                "method": "point_to_point_scaled",
                "distance": dist,
                "fitness": float(r.fitness),
                "inlier_rmse": float(r.inlier_rmse),
                "scale": 1.0 / sim3.decompose_sim3(M)[0],
            }
        )
    if source_normals is not None:
        bim_pc.normals = o3d.utility.Vector3dVector(
            sim3.apply_rotation(T0, np.asarray(source_normals, np.float64))
        )
    else:
        bim_pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4.0 * spacing, max_nn=30))
    r = reg.registration_icp(asb_pc, bim_pc, fine, M, reg.TransformationEstimationPointToPlane(), crit)
    if r.fitness > 0:
        M = np.asarray(r.transformation)
    trace.append(
        {
            "method": "point_to_plane",
            "distance": fine,
            "fitness": float(r.fitness),
            "inlier_rmse": float(r.inlier_rmse),
            "scale": 1.0 / sim3.decompose_sim3(M)[0],
        }
    )
    return sim3.invert_sim3(M) @ T0, {
        "spacing": spacing,
        "diagonal": diag,
        "passes": trace,
        "direction": "as-built -> BIM, inverted",
    }


def icp_mesh_to_cloud(
    vertices: np.ndarray, faces: np.ndarray, cloud: np.ndarray, T0: np.ndarray, cfg: IcpConfig
) -> tuple[np.ndarray, dict]:
    """``icp_with_scale`` from ``T0`` between ``cfg.n_samples`` seeded samples of the BIM mesh (with their
    face normals) and at most as many points of the as-built cloud (a seeded subsample)."""
    B, _, N = sample_surface(vertices, faces, cfg.n_samples, seed=0)
    A = np.asarray(cloud, np.float64)
    if len(A) > cfg.n_samples:
        A = A[np.random.default_rng(0).choice(len(A), cfg.n_samples, replace=False)]
    return icp_with_scale(B, A, T0, cfg, source_normals=N)


def run_icp(
    bim: BimArtifact,
    building: BuildingCloudArtifact,
    alignment: AlignmentArtifact,
    cfg: IcpConfig,
    run: RunFolder,
) -> AlignmentArtifact:
    """Stage "icp": ICP with scale from the alignment's current matrix; adds ``stages["icp"]``."""
    from bim_align.align.confidence import stage_confidence, stage_verifier
    from bim_align.align.initial import _read_points
    from bim_align.io.bim import read_bim
    from bim_align.io.colmap import read_sparse_model

    t0 = time.perf_counter()
    start_key = "init" if "init" in alignment.stages else None
    T_start = np.asarray(alignment.stages[start_key] if start_key else alignment.bim_to_sfm, dtype=np.float64)
    mesh = read_bim(bim)
    T, info = icp_mesh_to_cloud(mesh.vertices, mesh.faces, _read_points(building), T_start, cfg)
    art = alignment.model_copy(deep=True)
    art.stages["icp"] = T.tolist()
    if cfg.chain:
        art.bim_to_sfm = T.tolist()
        art.scale = sim3.decompose_sim3(T)[0]
    art.history["icp"] = {
        **info,
        "start": start_key or "bim_to_sfm",
        "chained": cfg.chain,
        "change": sim3.sim3_difference(T, T_start),
    }
    art.run_dir = str(run.root)
    # Verified like every stage (the top-level confidence follows it only when chained).
    cameras = (
        read_sparse_model(run.sfm_dir).cameras
        if (run.sfm_dir / "images.bin").is_file() or (run.sfm_dir / "images.txt").is_file()
        else {}
    )
    verifier = stage_verifier(run, cameras, mesh.vertices, mesh.faces, alignment)
    terms = verifier(T) if verifier is not None else None
    art.summary = {
        **art.summary,
        "stages_confidence": {
            **(art.summary.get("stages_confidence") or {}),
            "icp": stage_confidence(terms, T, alignment, float("nan"), {}, verifier=verifier),
        },
    }
    write_alignment(run, art, "icp")
    art.add_file("alignment", run.alignment_json)
    last = info["passes"][-1]
    art.summary = {
        **art.summary,
        "icp_fitness": last["fitness"],
        "icp_inlier_rmse": last["inlier_rmse"],
        "icp_scale": sim3.decompose_sim3(T)[0],
        "icp_change_deg": art.history["icp"]["change"]["rotation_deg"],
    }
    art.wall_s = time.perf_counter() - t0
    return art
