"""Overlays: feature edges, hidden-line removal, drawing conventions, per-stage images, export."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from test_report_support import boundary, drawn_mask, make_box_run, recall_within

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.evaluate.config import EvaluateConfig
from bim_align.evaluate.edges import DepthBuffer, distort_pixels, draw_polylines, feature_edges, visible_edges
from bim_align.evaluate.export import write_aligned_bim
from bim_align.evaluate.overlays import stage_transforms, write_overlays
from bim_align.geometry import look_at

K = np.array([[900.0, 0, 160], [0, 900.0, 120], [0, 0, 1]])


def _corner_camera() -> Camera:
    # Looking at a cube's (+,+,+) corner: 9 edges visible, the 3 meeting at (-,-,-) hidden.
    return Camera("c.png", K, look_at([6, 8, 10], [0, 0, 0]), 320, 240)


def test_feature_edges_of_a_cube_and_a_sheet():
    box = trimesh.creation.box([2, 2, 2])
    e = feature_edges(box, 30.0)
    assert e.shape == (12, 2, 3)
    assert np.allclose(np.linalg.norm(e[:, 0] - e[:, 1], axis=1), 2.0)  # no diagonals
    # Unmerged per-face vertices (as OBJ/IFC exports give) must not turn every edge into a boundary.
    split = trimesh.Trimesh(
        box.vertices[box.faces].reshape(-1, 3), np.arange(36).reshape(12, 3), process=False
    )
    assert feature_edges(split, 30.0).shape == (12, 2, 3)
    # An open square sheet: only its 4 boundary edges (the diagonal is flat).
    sheet = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]])
    assert feature_edges(sheet, 30.0).shape == (4, 2, 3)
    # A threshold above 90 degrees drops the cube's creases entirely.
    assert feature_edges(box, 95.0).shape == (0, 2, 3)


def test_hidden_edges_of_a_cube_are_removed():
    box = trimesh.creation.box([2, 2, 2])
    cam = _corner_camera()
    zbuf = DepthBuffer.of(box).zdepth(cam)
    hidden_vertex = np.array([-1.0, -1.0, -1.0])
    for e in feature_edges(box, 30.0):
        d = visible_edges(e[None], cam, zbuf)
        frac = d.n_visible_samples / max(d.n_samples, 1)
        drawn = sum(len(p) for p in d.polylines)
        if np.any(np.all(np.isclose(e, hidden_vertex), axis=1)):
            assert frac < 0.1 and drawn == 0, (e, frac, drawn)
        else:
            assert frac == 1.0 and drawn == d.n_samples, (e, frac)


def test_occluder_hides_the_part_of_an_edge_behind_it():
    # A wall at x in [-0.5, 0.5] stands between the camera and the middle of a long edge.
    wall = trimesh.creation.box(
        [1.0, 0.1, 3.0], transform=trimesh.transformations.translation_matrix([0, 2, 0])
    )
    cam = Camera(
        "w.png",
        np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]]),
        look_at([0, 6, 0], [0, 0, 0], up=(0, 0, 1)),
        320,
        240,
    )
    zbuf = DepthBuffer.of(wall).zdepth(cam)
    edge = np.array([[[-3.0, 0.0, 0.0], [3.0, 0.0, 0.0]]])
    d = visible_edges(edge, cam, zbuf)
    xs = np.concatenate([p[:, 0] for p in d.polylines])
    # The wall spans u = 160 +- 200 * 0.5 / 4 (its front face is 3.95 from the camera): 135..185 px.
    assert len(d.polylines) == 2
    assert not np.any((xs > 137) & (xs < 183))
    assert xs.min() < 61 and xs.max() > 259  # the edge spans u = 160 +- 200 * 3 / 6


def test_projection_lands_on_the_rendered_silhouette():
    # Drawn silhouettes must coincide with the ray-cast mask boundary (pixel-centre convention).
    box = trimesh.creation.box([2, 2, 2])
    cam = _corner_camera()
    depth = DepthBuffer.of(box)
    zbuf = depth.zdepth(cam)
    d = visible_edges(feature_edges(box, 30.0), cam, zbuf)
    img = draw_polylines(
        np.zeros((240, 320, 3), np.uint8), d.polylines, cam, color=(255, 255, 255), thickness=1
    )
    drawn = img.max(axis=2) > 60
    sil = boundary(np.isfinite(zbuf))
    assert recall_within(sil, drawn, 1.5) > 0.97
    # Shifting the camera's principal point by 3 px moves the lines off the silhouette.
    K2 = cam.K.copy()
    K2[0, 2] += 3
    shifted = Camera("c.png", K2, cam.cam_from_world, 320, 240)
    img2 = draw_polylines(
        np.zeros_like(img),
        visible_edges(feature_edges(box, 30.0), shifted, zbuf).polylines,
        shifted,
        color=(255, 255, 255),
        thickness=1,
    )
    assert recall_within(sil, img2.max(axis=2) > 60, 1.5) < 0.6


def test_distortion_matches_opencv():
    cam = Camera(
        "d.png",
        np.array([[500.0, 0, 320], [0, 480.0, 240], [0, 0, 1]]),
        np.eye(4),
        640,
        480,
        "OPENCV",
        [500.0, 480.0, 320.0, 240.0, -0.12, 0.03, 0.001, -0.002],
    )
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-1, 1, (50, 2)), rng.uniform(2, 4, 50)]
    uv, _ = cam.project(X)
    ref, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, np.array([-0.12, 0.03, 0.001, -0.002]))
    assert np.allclose(distort_pixels(uv, cam), ref.reshape(-1, 2), atol=1e-6)
    K1 = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    simple = Camera("s.png", K1, np.eye(4), 640, 480, "SIMPLE_RADIAL", [500.0, 320.0, 240.0, 0.05])
    ref2, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K1, np.array([0.05, 0, 0, 0]))
    assert np.allclose(distort_pixels(simple.project(X)[0], simple), ref2.reshape(-1, 2), atol=1e-6)
    # Pinhole cameras pass through unchanged.
    assert np.array_equal(distort_pixels(uv, Camera("p.png", cam.K, np.eye(4), 640, 480)), uv)


@pytest.fixture(scope="module")
def box_run(tmp_path_factory):
    return make_box_run(tmp_path_factory.mktemp("boxrun"))


def test_stage_overlays_follow_the_alignment_quality(box_run):
    run = box_run["run"]
    res = write_overlays(run.root, EvaluateConfig(overlay_max_images=8, contact_sheet_views=3, line_px=2))
    assert list(res.stages) == ["init", "coarse", "fine"]
    assert not res.missing
    recall = {}
    for stage, paths in res.stages.items():
        assert len(paths) == 8
        vals = []
        for rel in paths:
            name = Path(rel).stem + ".png"
            ov = cv2.imread(str(run.root / rel))
            photo = cv2.imread(str(run.root.parent / "images" / name))
            drawn = drawn_mask(ov, photo)
            drawn[:40] = False  # the stage label box
            vals.append(recall_within(boundary(box_run["masks"][name]), drawn, 2.0))
        recall[stage] = float(np.mean(vals))
    # Exact fine alignment: the drawn outline covers the building's silhouette; worse stages do not.
    assert recall["fine"] > 0.97
    assert recall["init"] < 0.4
    assert recall["init"] < recall["coarse"] < recall["fine"]
    sheet = cv2.imread(str(run.root / res.contact_sheet))
    # 4 rows (photo + 3 stages) of 240 px tiles, 3 columns of 320 px, 4 px gaps.
    assert sheet.shape[:2] == (4 * 240 + 5 * 4, 3 * 320 + 4 * 4)


def test_overlays_of_partial_runs_say_what_is_missing(tmp_path, box_run):
    run = box_run["run"]
    empty = tmp_path / "empty"
    empty.mkdir()
    res = write_overlays(empty)
    assert res.stages == {} and "alignment" in res.missing[0]
    # A run with an alignment but no BIM mesh.
    (tmp_path / "nobim").mkdir()
    (tmp_path / "nobim" / "alignment.json").write_text(run.alignment_json.read_text())
    res = write_overlays(tmp_path / "nobim")
    assert res.stages == {} and "mesh.npz" in res.missing[0]


def test_stage_transforms_adds_baselines_from_metrics(tmp_path, box_run):
    run = box_run["run"]
    d = tmp_path / "r"
    d.mkdir()
    (d / "alignment.json").write_text(run.alignment_json.read_text())
    manual = np.diag([2.0, 2.0, 2.0, 1.0])
    (d / "metrics.json").write_text(
        json.dumps({"stages": {"manual": {"bim_to_sfm": manual.tolist()}, "fine": {}}})
    )
    st = stage_transforms(d)
    assert list(st) == ["init", "coarse", "fine", "manual"]
    assert np.allclose(st["manual"], manual)
    assert np.allclose(st["fine"], box_run["stage_T"]["fine"])


def test_write_aligned_bim(tmp_path, box_run):
    run = box_run["run"]
    T = box_run["T"]
    mesh = write_aligned_bim(run.root / "bim" / "mesh.npz", T, tmp_path / "a.ply", tmp_path / "a.glb")
    bim = box_run["bim"]
    expect = bim.vertices @ T[:3, :3].T + T[:3, 3]
    back = trimesh.load(tmp_path / "a.ply", force="mesh", process=False)
    assert np.allclose(back.vertices, expect, atol=1e-5)
    assert np.allclose(mesh.vertices, expect)
    glb = trimesh.load(tmp_path / "a.glb", force="mesh")
    assert np.allclose(glb.bounds, back.bounds, atol=1e-4)
    # Volume scales by s^3 and stays positive (winding kept).
    s = np.cbrt(np.linalg.det(T[:3, :3]))
    assert back.volume == pytest.approx(bim.volume * s**3, rel=1e-6)
    with pytest.raises(InputError, match="mesh.npz|not found"):
        write_aligned_bim(tmp_path / "missing.ply", T, tmp_path / "x.ply")
    with pytest.raises(InputError, match="4x4"):
        write_aligned_bim(run.root / "bim" / "mesh.npz", np.eye(3), tmp_path / "x.ply")


def test_overlays_match_the_synthetic_surveys_building_labels(tmp_path):
    # Independent ground truth: the generator's own label images (its renderer, its conventions),
    # with the run in an SfM frame an arbitrary similarity away from the survey's world frame.
    from test_report_support import make_synthetic_run, small_synthetic_survey

    survey = small_synthetic_survey(tmp_path / "survey", seed=0, n_images=6)
    d = make_synthetic_run(survey, tmp_path / "run")
    res = write_overlays(d["run"].root, EvaluateConfig(overlay_max_images=6, line_px=1))
    building = survey.label_id("building")
    recall = {}
    for stage, paths in res.stages.items():
        vals = []
        for rel in paths:
            name = Path(rel).stem + ".jpg"
            ov = cv2.imread(str(d["run"].root / rel))
            photo = cv2.imread(str(survey.images_dir / name))
            drawn = drawn_mask(ov, photo, thresh=90)
            drawn[:30] = False
            target = boundary(survey.labels(name) == building)
            target[:30] = False
            # Building outline against ground or sky: clutter in front makes outlines the BIM lacks.
            lab = survey.labels(name)
            open_ = (lab == survey.label_id("ground")) | (lab == survey.label_id("sky"))
            near_open = cv2.dilate(open_.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            vals.append(recall_within(target & near_open, drawn, 2.0))
        recall[stage] = float(np.nanmean(vals))
    assert recall["fine"] > 0.95, recall  # 1.00 on all 24 views of the quick seed-0 survey
    assert recall["init"] < 0.45 and recall["coarse"] < recall["fine"] - 0.1, recall
