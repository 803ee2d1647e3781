"""The real-photo facade case (herz-jesus-p8 with its surveyed cameras) and the pieces that build it.

The pieces are checked on synthetic data (fast); building the case from ``../shared`` is slow and
skips when the shared data is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from bim_align.cameras import Camera
from bim_align.geometry import look_at
from bim_align.synthetic.real_facade import (
    FacadeCaseConfig,
    build_real_facade_case,
    fundamental,
    heightfield_mesh,
    projection,
    sampson,
    triangulate,
)

HJ = "real/herz-jesus-p8"


def _cams(n: int = 4) -> list[Camera]:
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    out = []
    for k in range(n):
        C = np.array([-8.0 + 4 * k, -12.0, 1.5 + 0.3 * k])
        out.append(Camera(f"{k}.jpg", K, look_at(C, np.array([0.0, 0.0, 2.0])), 640, 480))
    return out


def test_triangulation_and_epipolar_geometry_are_exact():
    rng = np.random.default_rng(0)
    cams = _cams()
    X = rng.uniform([-4, -1, 0], [4, 1, 5], (50, 3))
    uv = [c.project(X)[0] for c in cams]
    F = fundamental(cams[0], cams[2])
    assert sampson(F, uv[0], uv[2]).max() < 1e-6
    # A point moved off its epipolar line by 3 px is rejected by a 1.5 px threshold.
    moved = uv[2] + np.array([0.0, 3.0])
    assert np.median(sampson(F, uv[0], moved)) > 1.0
    Ps = [projection(c) for c in cams]
    for i in range(len(X)):
        Xi = triangulate(Ps, np.array([u[i] for u in uv]))
        assert np.linalg.norm(Xi - X[i]) < 1e-6


def test_heightfield_mesh_follows_the_relief_and_fills_small_holes():
    rng = np.random.default_rng(1)
    # A wall (relief 0) with a 2 m x 3 m portal recessed 0.6 m, and a 0.4 m hole in the points.
    P = rng.uniform([0, 0, 0], [10, 0, 6], (40000, 3))
    recess = (P[:, 0] > 4) & (P[:, 0] < 6) & (P[:, 2] < 3)
    P[recess, 1] = -0.6
    P[:, 1] += rng.normal(0, 0.005, len(P))
    hole = (np.abs(P[:, 0] - 8.0) < 0.2) & (np.abs(P[:, 2] - 4.0) < 0.2)
    P = P[~hole]
    V, F, stats = heightfield_mesh(P, 0.15, 2, 3)
    m = o3d.t.geometry.RaycastingScene()
    m.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    # Probe rays from the front (+y) towards the wall: hits at the true relief.
    probes = np.array([[2.0, 5.0, 2.0], [5.0, 5.0, 1.5], [8.0, 5.0, 4.0], [9.0, 5.0, 5.0]])
    rays = np.concatenate([probes, np.tile([0.0, -1.0, 0.0], (4, 1))], 1).astype(np.float32)
    t = m.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert np.allclose(5.0 - t, [0.0, -0.6, 0.0, 0.0], atol=0.03), t
    # Faces point out of the wall (+y), towards where the cameras are.
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    flat = np.abs(n[:, 1]) > 0.9 * np.linalg.norm(n, axis=1)
    assert np.all(n[flat, 1] > 0)
    assert stats["cells"] > 0.95 * (10 / 0.15) * (6 / 0.15) * 0.9


@pytest.fixture(scope="module")
def real_case(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = shared_data / HJ
    if not (src / "gt_cameras.json").is_file():
        pytest.skip(f"{src} not present")
    out = tmp_path_factory.mktemp("real") / "facade"
    build_real_facade_case(out, src, FacadeCaseConfig())
    return out


@pytest.mark.slow
def test_real_facade_case_ground_truth(real_case: Path):
    from bim_align.io.bim import read_mesh_file
    from bim_align.synthetic import load_survey

    s = load_survey(real_case)
    assert len(s.cameras) == 8 and all(c.width == 768 for c in s.cameras.values())
    m = read_mesh_file(s.bim_path)
    assert m.units == "unknown" and m.up_axis is None and not (s.bim_path.parent / "site.json").exists()
    M = s.bim_to_world
    scale = np.cbrt(np.linalg.det(M[:3, :3]))
    assert scale == pytest.approx(0.001) and s.units == "mm"
    assert np.linalg.norm(m.vertices.mean(axis=0)) * scale > 100  # far origin
    # BIM z is the world's up (the cameras' mean 'down', reversed).
    R = M[:3, :3] / scale
    down = np.mean([c.R[1] for c in s.cameras.values()], axis=0)
    assert R[:, 2] @ (-down / np.linalg.norm(down)) > 0.97
    Vw = m.vertices @ M[:3, :3].T + M[:3, 3]
    ext = np.ptp(m.vertices, axis=0) * scale
    assert ext[0] > 12 and ext[2] > 8, ext  # a facade, metres across and high
    corr = s.correspondences()
    err = [
        np.linalg.norm(
            s.cameras[c["image"]].project(M[:3, :3] @ np.array(c["bim"]) + M[:3, 3])[0][0] - c["pixel"]
        )
        for c in corr["correspondences"]
    ]
    assert len(err) >= 60 and {c["image"] for c in corr["correspondences"]} == set(s.cameras)
    # The truth explains the observed keypoints to a fraction of a pixel (real measurement noise).
    assert np.sqrt(np.mean(np.square(err))) < 0.5 and max(err) < 1.5
    # Correspondence points lie on the BIM mesh, and in front of every camera that sees them.
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(Vw.astype(np.float32)), o3d.core.Tensor(m.faces.astype(np.uint32)))
    X = np.array([M[:3, :3] @ np.array(c["bim"]) + M[:3, 3] for c in corr["correspondences"]])
    assert sc.compute_distance(o3d.core.Tensor(X.astype(np.float32))).numpy().max() < 0.05
    assert len(corr["pairs"]) == 30


@pytest.mark.slow
def test_real_facade_case_registers_in_sfm(real_case: Path, tmp_path: Path):
    from bim_align.config import preset
    from bim_align.io.images import scan_survey
    from bim_align.reconstruct.sfm import run_sfm
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic import load_survey

    s = load_survey(real_case)
    cfg = preset("quick")
    run = RunFolder(tmp_path / "run")
    run.start(cfg, "cpu")
    art = scan_survey(s.images_dir, run.root)
    rec = run_sfm(art, cfg.sfm, run)
    assert rec.registered == rec.total == 8
