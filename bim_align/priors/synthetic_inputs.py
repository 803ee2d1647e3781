"""Priors-stage inputs built from a synthetic survey's ground truth (tests, benchmarks, demo).

Lets the masks and depth priors be tested and benchmarked without running SfM and MVS: the
ground-truth cameras become a COLMAP text model (world frame = "SfM" frame), surface samples of
the as-built building and of the site mesh stand in for ``dense/building.ply`` and
``dense/dense.ply``, and the ground-truth z-depth stands in for the dense stage's depth maps.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bim_align.artifacts import (
    AlignmentArtifact,
    BimArtifact,
    BuildingCloudArtifact,
    DenseCloudArtifact,
    ReconstructionArtifact,
    SurveyArtifact,
)
from bim_align.cameras import Camera
from bim_align.run_folder import RunFolder, atomic_dir


def write_colmap_text(
    sfm: str | Path,
    cams: dict[str, Camera],
    pts: np.ndarray,
    depth: dict[str, np.ndarray],
    rel_tol: float = 0.01,
) -> None:
    """A COLMAP text model: one PINHOLE camera per image; a point is observed where the
    ground-truth depth agrees with its own depth within ``rel_tol`` (so hidden points are not)."""
    from scipy.spatial.transform import Rotation

    sfm = Path(sfm)
    sfm.mkdir(parents=True, exist_ok=True)
    cam_lines, img_lines = [], []
    tracks: list[list[str]] = [[] for _ in range(len(pts))]
    for k, (name, cam) in enumerate(sorted(cams.items()), start=1):
        fx, fy, cx, cy = cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]
        cam_lines.append(
            f"{k} PINHOLE {cam.width} {cam.height} {float(fx):.17g} {float(fy):.17g} {float(cx):.17g} {float(cy):.17g}"
        )
        qx, qy, qz, qw = Rotation.from_matrix(cam.R).as_quat()
        t = cam.t
        uv, z = cam.project(pts)
        D = depth[name]
        ok = (z > 0) & np.isfinite(uv).all(1)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        idx = np.nonzero(ok)[0]
        zd = D[uv[idx, 1].astype(int), uv[idx, 0].astype(int)]
        idx = idx[(zd > 0) & np.isfinite(zd) & (np.abs(zd - z[idx]) < rel_tol * z[idx])]
        obs = []
        for j, i in enumerate(idx):
            tracks[i].append(f"{k} {j}")
            obs.append(f"{float(uv[i, 0]):.17g} {float(uv[i, 1]):.17g} {i + 1}")
        img_lines.append(
            f"{k} {float(qw):.17g} {float(qx):.17g} {float(qy):.17g} {float(qz):.17g} {float(t[0]):.17g} {float(t[1]):.17g} {float(t[2]):.17g} {k} {name}"
        )
        img_lines.append(" ".join(obs))
    (sfm / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (sfm / "images.txt").write_text("\n".join(img_lines) + "\n")
    lines = [
        f"{i + 1} {float(p[0]):.17g} {float(p[1]):.17g} {float(p[2]):.17g} 128 128 128 0.5 {' '.join(tr)}"
        for i, (p, tr) in enumerate(zip(pts, tracks))
        if tr
    ]
    (sfm / "points3D.txt").write_text("\n".join(lines) + "\n")


def _sample(mesh_path: Path, n: int, seed: int) -> np.ndarray:
    import trimesh

    m = trimesh.load(str(mesh_path), force="mesh", process=False)
    pts, _ = trimesh.sample.sample_surface(m, n, seed=seed)
    return np.asarray(pts, np.float64)


def _write_cloud(path: Path, pts: np.ndarray) -> None:
    import open3d as o3d

    path.parent.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)))


@dataclass
class PriorsInputs:
    run: RunFolder
    survey: SurveyArtifact
    recon: ReconstructionArtifact
    dense: DenseCloudArtifact
    building: BuildingCloudArtifact
    bim: BimArtifact
    alignment: AlignmentArtifact
    """Stages 'true' (the ground truth) and 'coarse' (the truth perturbed, as after coarse alignment)."""


def perturbed(T: np.ndarray, diag_m: float, angle_deg: float, shift_frac: float, seed: int) -> np.ndarray:
    """``T`` followed by a world rotation of ``angle_deg`` about the building centre's vertical and a
    shift of ``shift_frac`` of the building diagonal: a residual misalignment of known size."""
    rng = np.random.default_rng(seed)
    a = np.deg2rad(angle_deg)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    P = np.eye(4)
    P[:3, :3] = R
    P[:3, 3] = shift_frac * diag_m * d
    return P @ T


def run_folder_from_survey(
    survey_dir: str | Path,
    run_dir: str | Path,
    *,
    building_points: int = 40000,
    site_points: int = 120000,
    sparse_points: int = 6000,
    seed: int = 0,
    coarse_angle_deg: float = 0.5,
    coarse_shift_frac: float = 0.005,
) -> PriorsInputs:
    """Lay out ``run_dir`` with sfm/, dense/, bim/ from the survey's ground truth; return the artifacts."""
    import trimesh

    from bim_align.io.images import scan_survey
    from bim_align.synthetic import load_survey

    sv = load_survey(survey_dir)
    run = RunFolder(run_dir)
    survey = scan_survey(sv.images_dir, run.root)
    depth = {}
    (run.dense_dir / "depth").mkdir(parents=True, exist_ok=True)
    for name in sv.cameras:
        z = np.asarray(sv.depth(name), np.float32)
        z = np.where(np.isfinite(z) & (z > 0), z, 0).astype(np.float32)
        depth[name] = z
        np.save(run.dense_dir / "depth" / f"{Path(name).stem}.npy", z)
    b_pts = _sample(sv.asbuilt_mesh_path, building_points, seed)
    site = _sample(sv.site_mesh_path, site_points, seed + 1)
    _write_cloud(run.building_ply, b_pts)
    _write_cloud(run.dense_ply, np.concatenate([site, b_pts]))
    rng = np.random.default_rng(seed)
    sparse = np.concatenate([site, b_pts])[rng.choice(len(site) + len(b_pts), sparse_points, replace=False)]
    with atomic_dir(run.sfm_dir) as tmp:  # replaces an earlier model's files, nobody else's
        write_colmap_text(tmp, sv.cameras, sparse, depth)
    mesh = trimesh.load(str(sv.bim_path), force="mesh", process=False)
    bim = bim_artifact_for_mesh(run, np.asarray(mesh.vertices), np.asarray(mesh.faces), sv.units, sv.alpha)
    T = np.asarray(sv.bim_to_world, np.float64)
    diag = float(np.linalg.norm(b_pts.max(0) - b_pts.min(0)))
    Tc = perturbed(T, diag, coarse_angle_deg, coarse_shift_frac, seed)
    align = AlignmentArtifact(
        run_dir=str(run.root), bim_to_sfm=Tc.tolist(), stages={"true": T.tolist(), "coarse": Tc.tolist()}
    )
    recon = ReconstructionArtifact(
        run_dir=str(run.root), registered=len(sv.cameras), total=len(sv.cameras), points=sparse_points
    )
    dense = DenseCloudArtifact(
        run_dir=str(run.root), method="ground_truth", n_points=len(site) + len(b_pts), depth_dir="dense/depth"
    )
    dense.add_file("dense", run.dense_ply)
    building = BuildingCloudArtifact(run_dir=str(run.root), n_points=len(b_pts))
    building.add_file("building", run.building_ply)
    return PriorsInputs(run, survey, recon, dense, building, bim, align)


def bim_artifact_for_mesh(
    run: RunFolder, vertices: np.ndarray, faces: np.ndarray, units: str, alpha: float | None
) -> BimArtifact:
    """``run/bim/`` written as the load-bim stage writes it (``io.bim.write_bim``: the float64 mesh.npz,
    elements.json, bim.ply), for a mesh that is one element, and its artifact."""
    from bim_align.io.bim import add_bim_files, write_bim
    from bim_align.io.ifc import ElementMesh

    V = np.asarray(vertices, np.float64)
    F = np.asarray(faces, np.int64)
    m_per_unit = None if alpha is None else alpha / 100.0
    mesh = ElementMesh(V, F, np.zeros(len(F), np.int32), ["bim"], ["mesh"], units, m_per_unit)
    write_bim(mesh, run.root / "bim")
    bim = BimArtifact(
        run_dir=str(run.root), units=units, alpha_cm_per_bim_unit=alpha, n_faces=len(F), n_vertices=len(V)
    )
    return add_bim_files(bim, run.root / "bim")
