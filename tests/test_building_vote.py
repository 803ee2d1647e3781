"""The building stage's photo vote (issue 14): building-cloud points that the views seeing them call not
building (a scaffold in front of a facade) are dropped; points no view sees are kept."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from helpers.geometry import box_cloud, box_views, ring_cameras
from test_priors_helpers import onnx_conv_segmenter

from bim_align.priors.building_vote import point_votes, vote_keep
from bim_align.reconstruct.config import BuildingConfig

BUILDING = ((-4.0, -3.0, 0.0), (4.0, 3.0, 6.0))
SCAFFOLD = [((-4.5, -3.5, 0.0), (4.5, -3.4, 6.4))] + [
    ((x, -3.4, z), (x + 0.1, -3.0, z + 0.1)) for x in (-3.0, 0.0, 3.0) for z in (2.0, 4.0)
]
"""A boarded scaffold: a 10 cm sheet 0.4 m in front of the building's y = -3 facade, a little higher and wider,
tied to it at two lifts."""


def _views(cams):
    """(z-depth, box hit: 0 building, then the scaffold's boxes and the ground, -1 sky) per camera."""
    return box_views(cams, [BUILDING, *SCAFFOLD])


def _photo(hit: np.ndarray) -> np.ndarray:
    """RGB: the building red, everything else blue (what the test's gate reads)."""
    img = np.zeros((*hit.shape, 3), np.uint8)
    img[..., 2] = 255
    img[hit == 0] = (255, 0, 0)
    return img


def _gate(tmp_path):
    """A model calling red pixels 'building' and blue ones 'not building' (a 1x1 conv on the colours)."""
    W = np.zeros((2, 3))
    W[0, 2], W[1, 0] = 1.0, 1.0
    model = onnx_conv_segmenter(tmp_path / "gate.onnx", W, np.zeros(2), hw=(150, 200))
    (tmp_path / "gate.classes.json").write_text(json.dumps(["not building", "building"]))
    return model


@pytest.fixture(scope="module")
def scene():
    cams = ring_cameras((0.0, 0.0, 3.0), n=12, distance=22.0, elevation=0.45)
    cloud = box_cloud([BUILDING, *SCAFFOLD], n=30_000)
    is_scaffold = cloud[:, 1] < -3.0 - 1e-6
    return cams, _views(cams), cloud, is_scaffold


def test_the_vote_drops_what_the_views_call_not_building_and_keeps_what_none_sees(scene, tmp_path):
    from bim_align.config import preset
    from bim_align.priors.segmentation import gate_segmenter

    cams, views, cloud, is_scaffold = scene
    model = gate_segmenter(str(_gate(tmp_path)), preset("quick").priors)
    calls = [(c, views[c.name][0], model.background_margin(_photo(views[c.name][1])) <= 0) for c in cams]
    cfg = BuildingConfig()
    seen, building = point_votes(cloud, calls, 0.15)
    keep = vote_keep(seen, building, cfg)
    assert (seen[is_scaffold] >= cfg.semantic_min_views).mean() > 0.7  # the views see the scaffold's front
    voted = is_scaffold & (seen >= cfg.semantic_min_views)
    assert not keep[voted].mean() > 0.02  # and drop it (but a few at its rim, where pixels mix)
    assert keep[~is_scaffold].mean() > 0.99  # the building stays
    # The facade behind the sheet: what the views see through the gaps is called building, the rest no view
    # sees (no evidence): it is kept (but where a tie meets it).
    behind = ~is_scaffold & (np.abs(cloud[:, 1] + 3.0) < 1e-6) & (np.abs(cloud[:, 0]) < 3.9)
    behind &= (cloud[:, 2] > 0.3) & (
        cloud[:, 2] < 5.5
    )  # above its foot, where the ground is within the tolerance
    assert (seen[behind] == 0).sum() > 500 and (seen[behind] >= 2).sum() > 20 and keep[behind].mean() > 0.99
    # Without depth maps no view sees anything: nothing is dropped.
    seen0, _ = point_votes(cloud, [(c, None, k) for c, _, k in calls], 0.15)
    assert not seen0.any() and vote_keep(seen0, np.zeros_like(seen0), cfg).all()


def test_the_building_stage_runs_the_vote_from_its_config(scene, tmp_path):
    """The pipeline's building stage (priors.building_vote.extract_building) on a run folder: the geometry
    alone keeps the sheet tied to the facade; with the model named in ``building.semantic_model``
    it is gone and the summary says how many points the vote dropped."""
    import open3d as o3d

    from bim_align.artifacts import DenseCloudArtifact, ReconstructionArtifact
    from bim_align.io.images import scan_survey
    from bim_align.priors.building_vote import extract_building
    from bim_align.priors.synthetic_inputs import write_colmap_text
    from bim_align.reconstruct.dense import read_ply_points
    from bim_align.run_folder import RunFolder

    cams, views, cloud, _ = scene
    run = RunFolder(tmp_path / "run")
    write_colmap_text(
        run.sfm_dir, {c.name: c for c in cams}, np.zeros((0, 3)), {c.name: views[c.name][0] for c in cams}
    )
    (run.dense_dir / "depth").mkdir(parents=True)
    img_dir = tmp_path / "images"
    img_dir.mkdir()
    for c in cams:
        np.save(run.dense_dir / "depth" / f"{c.name[:-4]}.npy", views[c.name][0])
        cv2.imwrite(str(img_dir / c.name), cv2.cvtColor(_photo(views[c.name][1]), cv2.COLOR_RGB2BGR))
    rng = np.random.default_rng(1)
    g = rng.uniform(-14, 14, (40_000, 2))
    dense = np.concatenate([cloud, np.c_[g, rng.normal(0, 0.003, len(g))]])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(dense))
    pc.colors = o3d.utility.Vector3dVector(np.full((len(dense), 3), 0.5))
    o3d.io.write_point_cloud(str(run.dense_ply), pc)
    den = DenseCloudArtifact(
        run_dir=str(run.root), method="test", n_points=len(dense), depth_dir="dense/depth"
    )
    den.add_file("dense", run.dense_ply)
    recon = ReconstructionArtifact(run_dir=str(run.root), registered=len(cams), total=len(cams))
    survey = scan_survey(img_dir, run.root)
    sheet = lambda P: ((P[:, 1] < -3.2) & (P[:, 2] > 0.5) & (P[:, 2] < 6.3)).sum()

    plain = extract_building(den, recon, BuildingConfig(semantic_model=None), run, survey)
    n_plain = sheet(read_ply_points(run.building_ply)[0])
    assert "semantic_vote" not in plain.summary and n_plain > 500
    voted = extract_building(den, recon, BuildingConfig(semantic_model=str(_gate(tmp_path))), run, survey)
    P = read_ply_points(run.building_ply)[0]
    vote = voted.summary["semantic_vote"]
    assert vote["views"] == vote["views_with_depth"] == len(cams) and vote["model"] == "gate.onnx"
    assert sheet(P) < 0.05 * n_plain and vote["dropped"] >= 0.9 * n_plain
    assert voted.n_points > 0.9 * (plain.n_points - n_plain)  # the building itself stays


def test_a_broken_vote_model_is_refused_by_the_preflight_before_any_stage(tmp_path):
    from bim_align.config import preset
    from bim_align.errors import InputError
    from bim_align.preflight import _check_models
    from bim_align.priors.building_vote import check_building_model

    cfg = preset("quick")
    assert check_building_model(cfg.building)["building_semantic_model"].endswith("zoo_building.onnx")
    assert check_building_model(BuildingConfig(semantic_model=None)) == {}
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    (tmp_path / "bad.classes.json").write_text('["not building", "building"]')
    cfg.building.semantic_model = str(tmp_path / "bad.onnx")
    with pytest.raises(InputError, match="bad.onnx"):
        _check_models(cfg)
    cfg.building.semantic_model = str(tmp_path / "absent.onnx")
    with pytest.raises(InputError, match="building.semantic_model"):
        _check_models(cfg)
