"""The coarse stage's ICP polish: applied when it stays near the 3DGS result, rejected otherwise."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from bim_align.align import sim3
from bim_align.align.config import IcpConfig, TrainConfig
from bim_align.align.refine import _icp_polish
from bim_align.align.sampling import sample_surface
from bim_align.run_folder import RunFolder


def _building() -> trimesh.Trimesh:
    # an L-shaped block with a tower: no symmetry ICP could slide along
    parts = [
        trimesh.creation.box(extents=[20.0, 8.0, 6.0]),
        trimesh.creation.box(extents=[8.0, 14.0, 6.0]),
        trimesh.creation.box(extents=[4.0, 4.0, 12.0]),
    ]
    parts[0].apply_translation([10.0, 4.0, 3.0])
    parts[1].apply_translation([4.0, 11.0, 3.0])
    parts[2].apply_translation([16.0, 2.0, 6.0])
    return trimesh.util.concatenate(parts)


def _scene(tmp_path, rng):
    mesh = _building()
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    T_true = sim3.sim3_matrix(0.05, sim3.project_to_so3(rng.normal(size=(3, 3))), [1.0, -2.0, 0.5])
    P = sim3.apply(T_true, sample_surface(V, F, 30000, seed=1)[0])
    P = P + rng.normal(0, 0.002, P.shape)  # MVS-like noise (4 cm at this scale)
    run = RunFolder(tmp_path / "run")
    run.dense_dir.mkdir(parents=True)
    o3d.io.write_point_cloud(str(run.building_ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P)))
    return V, F, T_true, run


def test_icp_polish_applies_near_and_rejects_far(tmp_path):
    rng = np.random.default_rng(3)
    V, F, T_true, run = _scene(tmp_path, rng)
    cfg = TrainConfig(icp_polish=True)

    centre = sim3.apply(T_true, V.mean(0)[None])[0]

    def perturbed(deg: float, ds: float) -> np.ndarray:
        return sim3.perturbation(deg, ds, 0.0, centre, seed=int(rng.integers(1 << 30))) @ T_true

    near = perturbed(1.5, 0.02)
    T, info = _icp_polish(near, V, F, run, cfg)
    assert info["outcome"] == "applied"
    before, after = sim3.sim3_difference(near, T_true), sim3.sim3_difference(T, T_true)
    assert after["rotation_deg"] < 0.3 and abs(after["scale_ratio"] - 1) < 0.003, after
    assert after["rotation_deg"] < before["rotation_deg"] / 4

    far = perturbed(25.0, 0.0)
    T, info = _icp_polish(far, V, F, run, cfg.model_copy(update={"icp_polish_max_deg": 3.0}))
    if info["outcome"] != "applied":  # ICP moved more than 3 degrees: the 3DGS result stands
        assert info["outcome"].startswith("rejected") and np.array_equal(T, far)
    else:
        assert info["change"]["rotation_deg"] <= 3.0

    (run.building_ply).unlink()
    T, info = _icp_polish(near, V, F, run, cfg)
    assert info["outcome"].startswith("skipped") and np.array_equal(T, near)


def test_icp_polish_uses_the_configured_icp_settings(tmp_path):
    rng = np.random.default_rng(3)
    V, F, T_true, run = _scene(tmp_path, rng)
    centre = sim3.apply(T_true, V.mean(0)[None])[0]
    near = sim3.perturbation(1.0, 0.01, 0.0, centre, seed=7) @ T_true
    cfg = TrainConfig(icp_polish=True)
    # default IcpConfig: two coarse and one fine point-to-point pass, then point-to-plane
    _, default = _icp_polish(near, V, F, run, cfg)
    assert [p["method"] for p in default["passes"]] == ["point_to_point_scaled"] * 3 + ["point_to_plane"]
    # the run's ICP section: no coarse passes, so only the fine point-to-point and the point-to-plane pass
    T, info = _icp_polish(near, V, F, run, cfg, icp_cfg=IcpConfig(coarse_fractions=[], n_samples=5000))
    assert [p["method"] for p in info["passes"]] == ["point_to_point_scaled", "point_to_plane"]
    assert info["outcome"] == "applied" and sim3.sim3_difference(T, T_true)["rotation_deg"] < 0.3
