"""Initial alignment (paper 2.3) on buildings with a known BIM -> SfM similarity."""

from __future__ import annotations

import json

import numpy as np
import open3d as o3d
import pytest
import trimesh

from bim_align.align import sim3
from bim_align.align.config import InitConfig
from bim_align.align.initial import cube_rotations, footprint_ious, initial_alignment, run_initial
from bim_align.align.sampling import sample_surface
from bim_align.artifacts import BuildingCloudArtifact
from bim_align.io.bim import load_bim
from bim_align.io.config import BimConfig
from bim_align.run_folder import RunFolder

Y_UP = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # world z-up -> BIM y-up (x_b = Y_UP x_w)


def l_building(seed: int) -> trimesh.Trimesh:
    """An L-shaped block with a tower at one corner: no rotational symmetry (metres, z-up)."""
    rng = np.random.default_rng(seed)
    L, W, H = rng.uniform(20, 40), rng.uniform(8, 15), rng.uniform(6, 12)
    w2, l2, th = rng.uniform(6, 10), rng.uniform(10, 20), H * rng.uniform(1.5, 2.5)
    tm = trimesh.transformations.translation_matrix
    return trimesh.util.concatenate(
        [
            trimesh.creation.box(extents=[L, W, H], transform=tm([L / 2, W / 2, H / 2])),
            trimesh.creation.box(extents=[w2, l2, H], transform=tm([w2 / 2, W + l2 / 2, H / 2])),
            trimesh.creation.box(extents=[5, 5, th], transform=tm([L - 3, 3, th / 2])),
        ]
    )


def asbuilt_cloud(mesh: trimesh.Trimesh, rng: np.random.Generator) -> np.ndarray:
    """What MVS sees: no ground-level underside, noise, stray points and uneven density."""
    P, _, _ = sample_surface(mesh.vertices, mesh.faces, 20000, seed=int(rng.integers(1 << 30)))
    P = P[P[:, 2] > 0.3]
    dense = P[P[:, 0] < np.median(P[:, 0])]  # one side photographed twice as often
    P = np.vstack([P, dense]) + rng.normal(scale=0.05, size=(len(P) + len(dense), 3))
    return np.vstack([P, rng.uniform(P.min(0), P.max(0), size=(200, 3))])


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return sim3.project_to_so3(rng.normal(size=(3, 3)))


def test_cube_group_has_24_distinct_proper_rotations():
    G = cube_rotations()
    assert G.shape == (24, 3, 3)
    np.testing.assert_allclose(G[0], np.eye(3))
    assert all(np.linalg.det(g) == pytest.approx(1.0) for g in G)
    assert len({g.round().astype(int).tobytes() for g in G}) == 24
    # Closed under composition: it is a group.
    keys = {g.round().astype(int).tobytes() for g in G}
    assert all((a @ b).round().astype(int).tobytes() in keys for a in G[:6] for b in G)


def test_footprint_iou_known_values():
    rng = np.random.default_rng(0)
    A = rng.random((20000, 3)) * [10.0, 10.0, 10.0]
    assert footprint_ious(A, A, 50).tolist() == pytest.approx([1.0, 1.0, 1.0])
    B = A + [5.0, 0.0, 0.0]  # half overlap along x: IoU 1/3 in XY and XZ, 1 in YZ
    np.testing.assert_allclose(footprint_ious(A, B, 60), [1 / 3, 1 / 3, 1.0], atol=0.04)


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_initial_alignment_recovers_known_similarity(seed):
    rng = np.random.default_rng(100 + seed)
    world = l_building(seed)
    A_world = asbuilt_cloud(world, rng)
    # BIM in millimetres, y-up for odd seeds, offset far from the origin as real models are.
    R_bim = Y_UP if seed % 2 else np.eye(3)
    bim_from_world = sim3.sim3_matrix(1000.0, R_bim, [5e4, 2e4, 0.0])
    sfm_from_world = sim3.sim3_matrix(
        np.exp(rng.uniform(-1, 1)), random_rotation(rng), rng.normal(size=3) * 5
    )
    T_true = sim3.compose(sfm_from_world, sim3.invert_sim3(bim_from_world))
    bim = world.copy()
    bim.apply_transform(bim_from_world)
    B, _, _ = sample_surface(bim.vertices, bim.faces, 6000, seed=1)
    res = initial_alignment(B, sim3.apply(sfm_from_world, A_world), InitConfig(n_samples=6000))
    err = sim3.sim3_difference(res.T, T_true)
    assert err["rotation_deg"] < 6.0
    assert abs(err["scale_ratio"] - 1.0) < 0.04
    # Translation error relative to the building's size in the SfM frame.
    size = np.linalg.norm(np.ptp(sim3.apply(sfm_from_world, A_world), axis=0))
    assert err["translation"] < 0.08 * size  # measured 1-5.5%: box centres of a cloud without its underside
    assert len(res.candidates) == 24


def test_up_prior_breaks_the_ties_of_a_symmetric_box(tmp_path):
    # A plain box has four equal-scoring candidates (its 180-degree symmetries); two of them are
    # upside down. The up prior must pick one that keeps the BIM's up axis pointing up.
    rng = np.random.default_rng(7)
    box = trimesh.creation.box(extents=[30.0, 12.0, 20.0])
    box.apply_translation([0, 0, 10.0])
    A_world, _, _ = sample_surface(box.vertices, box.faces, 8000, seed=3)
    R = random_rotation(rng)
    A = sim3.apply(sim3.sim3_matrix(2.0, R, [1.0, 2.0, 3.0]), A_world)
    B, _, _ = sample_surface(box.vertices, box.faces, 8000, seed=4)
    cfg = InitConfig(refine_steps_deg=[])
    up_bim, up_sfm = np.array([0.0, 0.0, 1.0]), R @ [0.0, 0.0, 1.0]
    res = initial_alignment(B, A, cfg, up_bim, up_sfm)
    assert len(res.info["tied"]) >= 4
    assert res.candidates[res.best_index]["up_cos"] > 0.99
    tied_cos = [res.candidates[i]["up_cos"] for i in res.info["tied"]]
    assert min(tied_cos) < -0.99  # the tie really contained upside-down candidates
    off = initial_alignment(B, A, cfg.model_copy(update={"use_up_prior": False}), up_bim, up_sfm)
    assert "tied" not in off.info and off.info["up_prior"] is False


def test_run_initial_writes_alignment_json_with_24_candidates(tmp_path):
    rng = np.random.default_rng(11)
    world = l_building(5)
    src = tmp_path / "src"
    src.mkdir()
    bim = world.copy()
    bim.apply_transform(sim3.sim3_matrix(100.0, Y_UP, [0, 0, 0]))  # centimetres, y-up
    (src / "bim.obj").write_text(trimesh.exchange.obj.export_obj(bim, include_normals=False))
    run = RunFolder(tmp_path / "run")
    bim_art = load_bim([str(src / "bim.obj")], BimConfig(units="cm", up_axis="y"), run)
    sfm_from_world = sim3.sim3_matrix(0.3, random_rotation(rng), [3.0, -1.0, 2.0])
    A = sim3.apply(sfm_from_world, asbuilt_cloud(world, rng))
    run.dense_dir.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(run.building_ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(A)))
    up = sfm_from_world[:3, :3] @ [0, 0, 1.0]
    up /= np.linalg.norm(up)
    building = BuildingCloudArtifact(run_dir=str(run.root), n_points=len(A), ground_plane=[*up.tolist(), 0.0])
    building.add_file("building", run.building_ply)
    art = run_initial(bim_art, building, None, InitConfig(n_samples=6000), run, seed=0)
    doc = json.loads(run.alignment_json.read_text())
    assert set(doc) >= {"bim_to_sfm", "stages", "scale", "units", "init_candidates"}
    assert len(doc["init_candidates"]) == 24
    assert sorted(c["rotation_index"] for c in doc["init_candidates"]) == list(range(24))
    assert all(0.0 <= c["score"] <= 3.0 for c in doc["init_candidates"])
    assert doc["units"] == {"bim": "cm", "alpha_cm_per_bim_unit": pytest.approx(1.0)}
    T_true = sim3.compose(sfm_from_world, sim3.sim3_matrix(0.01, Y_UP.T, [0, 0, 0]))
    err = sim3.sim3_difference(np.asarray(doc["bim_to_sfm"]), T_true)
    assert err["rotation_deg"] < 6.0 and abs(err["scale_ratio"] - 1) < 0.04
    assert np.allclose(doc["stages"]["init"], doc["bim_to_sfm"])
    # The ground plane gave a trusted up direction: the up-constrained yaw search chose the matrix,
    # none of the 24 is marked chosen, and the record says how far the paper's best one lies.
    assert doc["init_search"]["method"] == "up_yaw" and doc["init_search"]["up_source"] == "ground_plane"
    assert not any(c["chosen"] for c in doc["init_candidates"])
    assert doc["init_search"]["rotation_to_best_candidate_deg"] >= 0.0
    assert art.history["init"]["up_source"] == "ground_plane"
