"""Surface M0 (the building cloud's 2.5D model ray cast into the views) and the trusted M3."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from bim_align.priors.masks import MeshMaskRenderer, iou, trusted_m3
from bim_align.priors.segmentation import ProjectedCloudSegmenter
from bim_align.priors.surface import SurfaceSegmenter, footprint_model
from tests.helpers.geometry import look_at_camera

SIZE, HEIGHT, STEP = 10.0, 5.0, 0.1


def _walls_and_parapet() -> np.ndarray:
    """Points of a 10 x 10 x 5 box's walls and a 0.5 wide roof rim: the roof slab itself is textureless."""
    s = np.arange(0, SIZE + 1e-9, STEP)
    z = np.arange(0, HEIGHT + 1e-9, STEP)
    S, Z = np.meshgrid(s, z)
    S, Z = S.ravel(), Z.ravel()
    walls = [np.c_[S, 0 * S, Z], np.c_[S, 0 * S + SIZE, Z], np.c_[0 * S, S, Z], np.c_[0 * S + SIZE, S, Z]]
    X, Y = np.meshgrid(s, s)
    X, Y = X.ravel(), Y.ravel()
    rim = np.minimum.reduce([X, Y, SIZE - X, SIZE - Y]) < 0.5
    roof = np.c_[X[rim], Y[rim], np.full(rim.sum(), HEIGHT)]
    return np.concatenate([*walls, roof])


def _cameras(radius: float = 22.0, height: float = 16.0) -> dict:
    c = np.array([SIZE / 2, SIZE / 2, HEIGHT / 2])
    cams = {}
    for k, a in enumerate(np.radians([20, 110, 200, 290])):
        centre = c + radius * np.array([np.cos(a), np.sin(a), 0.0]) + [0, 0, height]
        cams[f"{k}.png"] = look_at_camera(f"{k}.png", centre, c, f=150.0, width=160, height=120)
    return cams


def _box() -> trimesh.Trimesh:
    return trimesh.creation.box(bounds=[[0, 0, 0], [SIZE, SIZE, HEIGHT]])


@pytest.fixture(scope="module")
def scene():
    pts, cams = _walls_and_parapet(), _cameras()
    box = _box()
    truth = MeshMaskRenderer(box.vertices, box.faces)
    return pts, cams, truth


def test_footprint_model_is_a_closed_prism_of_the_building(scene):
    pts, _, _ = scene
    V, _, info = footprint_model(pts, np.array([0.0, 0.0, 1.0]), cell=0.2)
    assert V[:, 2].max() == pytest.approx(HEIGHT, abs=0.05)
    assert V[:, 2].min() == pytest.approx(0.0, abs=0.05)
    # the footprint covers the whole box, filled roof included, to within a cell or so
    assert info["footprint_cells"] * 0.2**2 == pytest.approx(SIZE**2, rel=0.1)
    assert info["occupied_cells"] < 0.4 * info["footprint_cells"]  # most of it had no points


def test_footprint_model_stands_on_the_walls_foot_not_on_noise_below_the_ground(scene):
    pts, _, _ = scene
    rng = np.random.default_rng(0)
    # 2 % of the cloud: MVS noise and a basement edge up to 1.5 below the ground, inside the footprint
    noise = np.c_[rng.uniform(1, SIZE - 1, (len(pts) // 50, 2)), rng.uniform(-1.5, -0.5, len(pts) // 50)]
    _, _, info = footprint_model(np.concatenate([pts, noise]), np.array([0.0, 0.0, 1.0]), cell=0.2)
    assert info["base"] == pytest.approx(0.0, abs=0.05)
    assert (
        np.percentile(np.concatenate([pts, noise])[:, 2], 0.5) < -0.5
    )  # where the lowest points would put it


def test_surface_m0_fills_the_textureless_roof_that_the_point_m0_leaves_open(scene):
    pts, _, truth = scene
    cams = _cameras(radius=5.0, height=24.0)  # steep views: the far walls do not show through the slab
    img = np.zeros((120, 160, 3), np.uint8)
    surf = SurfaceSegmenter(pts, cams)
    proj = ProjectedCloudSegmenter(pts, None, cams)
    roof = trimesh.Trimesh(
        [[1.5, 1.5, HEIGHT], [8.5, 1.5, HEIGHT], [8.5, 8.5, HEIGHT], [1.5, 8.5, HEIGHT]],
        [[0, 1, 2], [0, 2, 3]],
    )
    inner = MeshMaskRenderer(roof.vertices, roof.faces)
    for name, cam in cams.items():
        t = truth.mask(cam)
        ms, mp = surf.segment(img, name), proj.segment(img, name)
        slab = inner.mask(cam)
        assert slab.sum() > 200
        assert mp[slab].mean() < 0.5, "the point M0 was expected to have a hole in the roof"
        assert ms[slab].mean() > 0.99
        assert iou(ms, t) > 0.93
        assert iou(ms, t) > iou(mp, t) + 0.1


def test_an_occluder_in_front_is_excluded(scene, tmp_path):
    pts, cams, truth = scene
    pole = trimesh.creation.box(
        bounds=[[-6, 3, 0], [-5, 4, 14]]
    )  # a tall post between the camera and the wall
    both = trimesh.util.concatenate([_box(), pole])
    dense = MeshMaskRenderer(both.vertices, both.faces)
    name, cam = "2.png", cams["2.png"]  # at 200 deg: the post stands in front of the x = 0 wall
    _, z = dense.hits(cam)
    np.save(tmp_path / "2.npy", np.where(np.isfinite(z), z, 0).astype(np.float32))
    m0 = SurfaceSegmenter(pts, cams, depth_dir=tmp_path).segment(np.zeros((120, 160, 3), np.uint8), name)
    hit_b, zb = truth.hits(cam)
    hidden = hit_b & (z < 0.9 * zb)  # building pixels the post hides
    assert hidden.sum() > 50
    assert m0[hidden].mean() < 0.02
    assert m0[hit_b & ~hidden].mean() > 0.97
    # without the dense depth the post's pixels are (wrongly) building: the z-buffer is what drops them
    assert SurfaceSegmenter(pts, cams).segment(np.zeros((120, 160, 3), np.uint8), name)[hidden].mean() > 0.97


def _disc(shape, c, r):
    y, x = np.mgrid[: shape[0], : shape[1]]
    return (x - c[0]) ** 2 + (y - c[1]) ** 2 < r * r


def test_m3_is_not_worse_than_m1_when_m0_is_bad():
    shape = (120, 160)
    truth = _disc(shape, (80, 60), 40)
    m1 = _disc(shape, (83, 60), 40)  # the BIM a few pixels off
    m2 = m1.copy()
    evidence = np.ones(shape, bool)
    bad = _disc(shape, (20, 20), 15)  # a building cloud that found clutter, not the building
    m3, info = trusted_m3(m2, m1, bad, evidence, np.ones(shape, bool))
    assert not info["m0_trusted"] and info["m0_m1_iou"] < 0.1
    assert iou(m3, truth) >= iou(m1, truth)
    assert iou(m2 & bad, truth) < 0.2 * iou(m1, truth)  # what the paper's M2 & M0 would give


def test_trusted_m0_cuts_an_occluder_where_it_has_evidence_and_falls_back_in_its_holes():
    shape = (120, 160)
    truth = _disc(shape, (80, 60), 40)
    crane = np.zeros(shape, bool)
    crane[:, 70:76] = True
    truth_visible = truth & ~crane
    m1 = truth.copy()
    m0 = truth_visible.copy()
    hole = _disc(shape, (95, 60), 12)
    m0[hole] = False  # an MVS hole in a textureless slab
    evidence = ~hole
    m3, info = trusted_m3(m1, m1, m0, evidence, np.ones(shape, bool))
    assert info["m0_trusted"] and info["m0_evidence"] < 1.0
    assert not m3[crane].any()
    assert m3[hole & truth].all()
    assert iou(m3, truth_visible) > iou(m1, truth_visible)
    assert iou(m3, truth_visible) > iou(m1 & m0, truth_visible)


def test_m3_is_m1_where_m0_has_no_evidence_so_a_worse_m2_cannot_pull_it_below_m1():
    shape = (120, 160)
    truth = _disc(shape, (80, 60), 40)
    m1 = _disc(shape, (77, 60), 40)  # the BIM three pixels off
    # M2 adds segments that spill over the building's edge: worse than M1
    spill = np.zeros(shape, bool)
    spill[10:110, 120:135] = True
    m2 = m1 | spill
    assert iou(m2, truth) < iou(m1, truth) - 0.05
    m0 = truth | spill  # an M0 that agrees with the spill, but with no evidence anywhere
    ones, none = np.ones(shape, bool), np.zeros(shape, bool)
    m3, info = trusted_m3(m2, m1, m0, none, ones, support=none)
    assert info["m0_trusted"] and info["m0_evidence"] == 0.0
    assert (m3 == m1).all()  # pixel for pixel M1: no evidence, no change
    # stereo support on the left half only: M0 changes M1 there (right), the spill is unsupported (kept out)
    left = np.zeros(shape, bool)
    left[:, :80] = True
    m3, _ = trusted_m3(m2, m1, m0, left, ones, support=left)
    assert (m3[:, 80:] == m1[:, 80:]).all() and not (m3 & spill & ~m1).any()
    assert iou(m3, truth) > iou(m1, truth) > iou(m2 & m0, truth)


def _red_blue_gate(tmp_path, hw=(120, 160)):
    """A gate model that calls blue pixels 'not building' and red ones 'building' (a 1x1 conv on the colours)."""
    import json

    from test_priors_helpers import onnx_conv_segmenter

    from bim_align.priors.config import PriorsConfig
    from bim_align.priors.segmentation import surface_gate

    W = np.zeros((2, 3))
    W[0, 2], W[1, 0] = 1.0, 1.0  # class 0 <- blue, class 1 <- red
    model = onnx_conv_segmenter(tmp_path / "gate.onnx", W, np.zeros(2), hw=hw)
    (tmp_path / "gate.classes.json").write_text(json.dumps(["not building", "building"]))
    return surface_gate(PriorsConfig(surface_gate_model=str(model)))


def test_the_gate_vetoes_exactly_the_pixels_it_calls_not_building(scene, tmp_path):
    pts, cams, _ = scene
    img = np.zeros((120, 160, 3), np.uint8)
    img[:, :80, 2] = 255  # left half blue: not building to the gate
    img[:, 80:, 0] = 255  # right half red: building
    gate = _red_blue_gate(tmp_path)
    plain = SurfaceSegmenter(pts, cams)
    gated = SurfaceSegmenter(pts, cams, gate=gate)
    assert gated.name == "surface" and gated.gate_name == "gate.onnx"
    for name in cams:
        a, b = plain.segment(img, name), gated.segment(img, name)
        assert a[:, :78].sum() > 100 and a[:, 82:].sum() > 100  # the building shows on both halves
        assert not b[:, :78].any()  # vetoed
        assert np.array_equal(b[:, 82:], a[:, 82:])  # kept as the geometry has it
        assert not (b & ~a).any()  # the gate only removes
    # threshold 0 keeps every pixel (the surface model alone); 1 keeps none
    name = next(iter(cams))
    assert np.array_equal(
        SurfaceSegmenter(pts, cams, gate=gate, gate_threshold=0.0).segment(img, name),
        plain.segment(img, name),
    )
    assert not SurfaceSegmenter(pts, cams, gate=gate, gate_threshold=1.0).segment(img, name).any()


def test_gate_files_resolve_the_shipped_model_and_name_what_is_missing(tmp_path):
    from bim_align.errors import InputError
    from bim_align.priors.surface import WEIGHTS, gate_files

    model, classes = gate_files("builtin:zoo_building")
    assert model == WEIGHTS / "zoo_building.onnx" and model.is_file() and classes.is_file()
    assert gate_files(None) is None
    with pytest.raises(InputError, match="builtin:zoo_building"):
        gate_files("builtin:nonesuch")
    (tmp_path / "m.onnx").write_bytes(b"")
    with pytest.raises(InputError, match="m.classes.json"):
        gate_files(str(tmp_path / "m.onnx"))
    with pytest.raises(InputError, match="does not exist"):
        gate_files(str(tmp_path / "absent.onnx"))


def test_a_broken_gate_model_is_refused_before_any_stage(tmp_path):
    from bim_align.errors import InputError
    from bim_align.priors.config import PriorsConfig
    from bim_align.priors.model_choice import validate_models

    checked = validate_models(PriorsConfig())  # the default: the shipped gate
    assert checked["surface_gate_model"].endswith("zoo_building.onnx")
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    (tmp_path / "bad.classes.json").write_text('["not building", "building"]')
    with pytest.raises(InputError, match="bad.onnx"):
        validate_models(PriorsConfig(surface_gate_model=str(tmp_path / "bad.onnx")))
    assert "surface_gate_model" not in validate_models(PriorsConfig(surface_gate_model=None))
