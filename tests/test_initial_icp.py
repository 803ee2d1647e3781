"""ICP with scale (the classical peer) from a perturbed initial alignment."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from bim_align.align import sim3
from bim_align.align.config import IcpConfig
from bim_align.align.icp import icp_with_scale, run_icp
from bim_align.align.sampling import sample_surface
from bim_align.artifacts import AlignmentArtifact, BuildingCloudArtifact
from bim_align.io.bim import load_bim
from bim_align.io.config import BimConfig
from bim_align.run_folder import RunFolder

sys.path.insert(0, str(Path(__file__).parent))
from test_initial import asbuilt_cloud, l_building


def _perturb(T: np.ndarray, deg: float, scale: float, shift: np.ndarray) -> np.ndarray:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    R = trimesh.transformations.rotation_matrix(np.radians(deg), axis)[:3, :3]
    return sim3.sim3_matrix(scale, R, shift) @ T


def test_icp_recovers_rotation_scale_and_shift():
    rng = np.random.default_rng(3)
    world = l_building(1)
    A = asbuilt_cloud(world, rng)
    B, _, _ = sample_surface(world.vertices, world.faces, 15000, seed=5)
    T0 = _perturb(np.eye(4), 3.0, 1.03, np.array([0.6, -0.4, 0.3]))  # a typical initial alignment error
    T, info = icp_with_scale(B, A, T0, IcpConfig())
    err = sim3.sim3_difference(T, np.eye(4))
    assert err["rotation_deg"] < 0.3, err
    assert abs(err["scale_ratio"] - 1) < 0.005, err
    assert err["translation"] < 0.1, err  # metres on a ~35 m building with 5 cm noise
    assert (
        info["passes"][-1]["method"] == "point_to_plane" and info["passes"][-1]["fitness"] > 0.6
    )  # BIM undersides are not in the cloud


def test_run_icp_adds_a_peer_stage(tmp_path):
    rng = np.random.default_rng(4)
    world = l_building(2)
    src = tmp_path / "src"
    src.mkdir()
    (src / "bim.obj").write_text(trimesh.exchange.obj.export_obj(world, include_normals=False))
    run = RunFolder(tmp_path / "run")
    bim_art = load_bim([str(src / "bim.obj")], BimConfig(units="m", up_axis="z"), run)
    sfm_from_bim = sim3.sim3_matrix(0.5, sim3.project_to_so3(rng.normal(size=(3, 3))), [1.0, 2.0, 3.0])
    A = sim3.apply(sfm_from_bim, asbuilt_cloud(world, rng))
    run.dense_dir.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(run.building_ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A)))
    building = BuildingCloudArtifact(run_dir=str(run.root), n_points=len(A))
    building.add_file("building", run.building_ply)
    T_init = _perturb(sfm_from_bim, 2.5, 0.97, np.array([0.3, 0.1, -0.2]))
    init = AlignmentArtifact(
        run_dir=str(run.root),
        bim_to_sfm=T_init.tolist(),
        stages={"init": T_init.tolist()},
        scale=0.485,
        units={"bim": "m", "alpha_cm_per_bim_unit": 100.0},
    )
    run.alignment_json.write_text(
        json.dumps(
            {
                "bim_to_sfm": init.bim_to_sfm,
                "stages": init.stages,
                "scale": 0.485,
                "units": init.units,
                "init_candidates": [],
            }
        )
    )
    art = run_icp(bim_art, building, init, IcpConfig(n_samples=6000), run)
    doc = json.loads(run.alignment_json.read_text())
    assert set(doc["stages"]) == {"init", "icp"}
    np.testing.assert_allclose(doc["bim_to_sfm"], T_init)  # a peer row: not chained by default
    err = sim3.sim3_difference(np.asarray(doc["stages"]["icp"]), sfm_from_bim)
    assert err["rotation_deg"] < 0.3 and abs(err["scale_ratio"] - 1) < 0.005
    assert sim3.sim3_difference(T_init, sfm_from_bim)["rotation_deg"] > 2.0  # ICP really moved it
    chained = run_icp(bim_art, building, init, IcpConfig(n_samples=6000, chain=True), run)
    np.testing.assert_allclose(chained.bim_to_sfm, chained.stages["icp"])
    assert art.history["icp"]["start"] == "init"
