"""The report's progress section, the status pictures and ``elements.glb`` on a hand-made run (fast)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from test_progress_support import ELEMENTS, IDS, element_meshes, make_progress_run, records

from bim_align.evaluate.progress_report import (
    PROGRESS_PLOTS,
    VIEWER_JS,
    BimFaces,
    deviation_scale,
    face_deviation_rgb,
    storey_rows,
)
from bim_align.evaluate.report import write_report
from bim_align.progress.glb import elements_scene, up_to_y
from bim_align.progress.status import STATUS_COLORS, status_rgb
from bim_align.progress.views import OBLIQUES, PLAN, colour_image, render_faces

NAMES = list(ELEMENTS)


@pytest.fixture(scope="module")
def reported(tmp_path_factory: pytest.TempPathFactory) -> dict:
    run = make_progress_run(tmp_path_factory.mktemp("progress_report"))
    art = write_report(run.root, overlays=False, export=False)
    return {"run": run, "art": art, "md": run.report_md.read_text(), "html": run.report_html.read_text()}


def test_section_comes_first_with_counts_per_status_and_storey(reported: dict) -> None:
    md = reported["md"]
    assert md.index("## Summary") < md.index("## Progress: what is built") < md.index("## Survey")
    for status, n in {"built": 2, "deviating": 1, "partial": 0, "not_built": 1, "not_visible": 1}.items():
        assert re.search(rf"^\| {status} \| {n} \|", md, re.MULTILINE), status
    assert "| Level 0 | 2 | 0 | 0 | 1 | 0 | 3 |" in md
    assert "| Level 1 | 0 | 1 | 0 | 0 | 1 | 2 |" in md
    assert "elements: 2 built, 1 deviating, 1 not_built, 1 not_visible" in md
    assert reported["art"].summary["progress"]["counts"]["not_built"] == 1


def test_lists_exactly_the_not_built_and_deviating_elements(reported: dict) -> None:
    listed = reported["md"].split("### Not built or deviating (2)")[1].split("\n## ")[0]
    rows = [r for r in listed.splitlines() if r.startswith("| ") and not r.startswith("| element")]
    assert [r.split(" | ")[0].strip("| ") for r in rows] == ["W1", "C2"]
    assert "| 4.20 |" in rows[0]


def test_pictures_written_and_embedded(reported: dict) -> None:
    run = reported["run"]
    for name in PROGRESS_PLOTS:
        img = cv2.imread(str(run.root / "report_files" / name))
        assert img is not None and img.shape[0] > 200 and img.shape[1] > 500, name
        assert f"report_files/{name}" in reported["md"]
    assert reported["html"].count("data:image/png;base64,") == len(PROGRESS_PLOTS)
    assert reported["art"].summary["progress"]["pictures"] == list(PROGRESS_PLOTS)
    # The viewer: the pinned script copied beside the report, the GLB embedded as a data URI.
    assert (run.root / "report_files" / VIEWER_JS).read_bytes() == (
        Path(__file__).parents[1] / "bim_align" / "evaluate" / "vendor" / VIEWER_JS
    ).read_bytes()
    assert '<model-viewer id="progress-viewer" src="data:model/gltf-binary;base64,' in reported["html"]
    assert "[3D view: progress/elements.glb](progress/elements.glb)" in reported["md"]


def test_without_progress_the_report_says_so_and_misses_nothing_new(tmp_path: Path) -> None:
    run = make_progress_run(tmp_path)
    (run.progress_dir / "elements.json").unlink()
    art = write_report(run.root, overlays=False, export=False)
    md = run.report_md.read_text()
    assert "`progress/elements.json` is missing" in md and "<model-viewer" not in run.report_html.read_text()
    assert not any("progress" in m for m in art.summary["missing"])
    assert not any((run.root / "report_files" / n).exists() for n in PROGRESS_PLOTS)


def _bim() -> BimFaces:
    V, F, fe = element_meshes()
    return BimFaces(V, F, fe, list(IDS.values()), "z", "mm")


def _pixel(img, bim: BimFaces, point_mm) -> tuple[int, int]:
    """Pixel (row, col) of a BIM point in the plan view (x right, y up on the screen)."""
    lo, hi = bim.vertices.min(0), bim.vertices.max(0)
    c = 0.5 * (lo + hi)
    h, w = img.face.shape
    return (
        int(h / 2 - (point_mm[1] - c[1]) / img.extent_px),
        int(w / 2 + (point_mm[0] - c[0]) / img.extent_px),
    )


def test_plan_view_shows_each_top_in_its_status_colour() -> None:
    bim = _bim()
    img = render_faces(bim.vertices, bim.faces, PLAN, "z", width=400)
    status_of = {r.id: r.status for r in records()}
    rgb = colour_image(img, np.array([status_rgb(status_of[bim.element_ids[e]]) for e in bim.face_element]))
    for name in ("C1", "C2", "W1", "B1"):
        r, c = _pixel(img, bim, ELEMENTS[name][0])
        assert bim.face_element[img.face[r, c]] == NAMES.index(name), name
        want = np.array(status_rgb(ELEMENTS[name][4]))
        got = rgb[r, c]
        # Shaded: the status colour times one factor.
        assert np.allclose(got / img.shade[r, c], want, atol=1e-6), name
    assert (img.face == -1).any() and (img.face >= 0).mean() > 0.7  # the slab fills the plan, margins empty
    # The outline separates C1 from the slab of the same status.
    r, c = _pixel(img, bim, (-4000 - 200, -2000, 0))
    outlined = colour_image(img, np.ones((len(bim.faces), 3)), bim.face_element)
    assert np.allclose(outlined[r - 2 : r + 3, c - 2 : c + 3].min(axis=(0, 1)), 0.15)


def test_obliques_see_the_sides_and_hide_what_is_behind() -> None:
    bim = _bim()
    for v in OBLIQUES:
        img = render_faces(bim.vertices, bim.faces, v, "z", width=300)
        seen = set(bim.face_element[img.face[img.face >= 0]].tolist())
        assert {NAMES.index(n) for n in ("Slab", "C1", "C2", "W1")} <= seen, v.name
    # From the south-west the wall's south face is seen, from the north-east its north face.
    V, F = bim.vertices, bim.faces
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    wall = bim.face_element == NAMES.index("W1")
    for v, sign in zip(OBLIQUES, (-1, 1)):
        img = render_faces(V, F, v, "z", width=300)
        faces = np.unique(img.face[img.face >= 0])
        wall_faces = faces[wall[faces]]
        ny = n[wall_faces, 1] / np.linalg.norm(n[wall_faces], axis=1)
        assert (ny * sign > 0.9).any() and not (ny * sign < -0.9).any(), v.name


def test_deviation_heat_map_colours_built_by_offset_and_greys_the_rest() -> None:
    bim = _bim()
    recs = records()
    vmax = deviation_scale(recs, 3.0)
    assert vmax == pytest.approx(6.0)  # twice the tolerance exceeds the largest offset (4.2)
    rgb = face_deviation_rgb(bim, recs, vmax)
    from matplotlib import colormaps

    per = {NAMES[e]: rgb[bim.face_element == e][0] for e in range(len(NAMES))}
    assert np.allclose(per["W1"], colormaps["plasma"](4.2 / 6.0)[:3])
    assert np.allclose(per["C1"], colormaps["plasma"](0.6 / 6.0)[:3])
    assert np.allclose(per["C2"], status_rgb(None)) and np.allclose(per["B1"], status_rgb(None))


def test_glb_colours_by_status_with_the_points(tmp_path: Path) -> None:
    run = make_progress_run(tmp_path, n_points=3000)
    scene = trimesh.load(run.progress_dir / "elements.glb")
    statuses = {e[4] for e in ELEMENTS.values()}
    assert set(scene.geometry) == statuses | {"asbuilt"}
    _, _, fe = element_meshes()
    for st in statuses:
        g = scene.geometry[st]
        want = [int(STATUS_COLORS[st][i : i + 2], 16) for i in (1, 3, 5)]
        assert list(g.visual.material.baseColorFactor[:3]) == want, st
        n_faces = sum(int((fe == k).sum()) for k, e in enumerate(ELEMENTS.values()) if e[4] == st)
        assert len(g.faces) == n_faces, st
    assert len(scene.geometry["asbuilt"].vertices) == 1500  # subsampled to max_points
    # Metres and Y-up: the 3.3 m from the slab's underside to the wall tops is the scene's y extent.
    lo, hi = scene.bounds
    assert hi[1] - lo[1] == pytest.approx(3.3, abs=1e-3)
    assert hi[0] - lo[0] == pytest.approx(12.0, abs=1e-3)


def test_glb_scene_records_elements_per_status_and_the_centre() -> None:
    V, F, fe = element_meshes()
    ids = list(IDS.values())
    scene = elements_scene(V + 5e6, F, fe, ids, {IDS["C1"]: "built"})  # far origin; unknown statuses
    assert scene.metadata["elements_by_status"]["built"] == [IDS["C1"]]
    assert sorted(scene.metadata["elements_by_status"]["no_record"]) == sorted(set(ids) - {IDS["C1"]})
    assert np.allclose(scene.metadata["bim_centre"], 0.5 * (V.min(0) + V.max(0)) + 5e6)
    # float32 geometry about the centre keeps millimetres 5 km from the origin
    g = scene.geometry["built"]
    assert np.abs(g.vertices).max() < 7000
    for axis, expected in (("z", [0, 1, 0]), ("-y", [0, 1, 0]), ("y", [0, 1, 0])):
        a = np.zeros(3)
        a["xyz".index(axis[-1])] = -1 if axis.startswith("-") else 1
        assert np.allclose(up_to_y(axis) @ a, expected), axis
        assert np.isclose(np.linalg.det(up_to_y(axis)), 1.0)


def test_storey_rows_keep_order_and_unassigned() -> None:
    recs = records()
    recs[0] = recs[0].model_copy(update={"storey": None})
    rows = storey_rows(recs)
    assert [r[0] for r in rows] == ["-", "Level 0", "Level 1"] and sum(r[-1] for r in rows) == len(recs)


def test_bim_up_declared_or_from_the_ground_plane() -> None:
    from bim_align.artifacts import BuildingCloudArtifact
    from bim_align.progress.stage import bim_up

    R = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])[:3, :3]
    M = np.eye(4)
    M[:3, :3] = 2.0 * R.T  # SfM -> BIM: the SfM frame is the BIM frame turned by R
    n_sfm = R @ np.array([0.0, 1.0, 0.0])  # the ground's normal, seen in the SfM frame
    building = BuildingCloudArtifact(
        run_dir="/nowhere", n_points=1, eps=0.1, ground_plane=[*n_sfm.tolist(), 0.3]
    )
    assert np.allclose(bim_up(None, M, building), [0.0, 1.0, 0.0])
    assert bim_up("z", M, building) == [0.0, 0.0, 1.0] and bim_up(None, M, None) is None


def test_a_y_up_bim_renders_as_its_z_up_twin() -> None:
    bim = _bim()
    to_y = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # z -> y, y -> -z
    a = render_faces(bim.vertices, bim.faces, PLAN, "z", width=200)
    b = render_faces(bim.vertices @ to_y.T, bim.faces, PLAN, [0.0, 1.0, 0.0], width=200)
    assert a.face.shape == b.face.shape
    agree = (bim.face_element[np.maximum(a.face, 0)] == bim.face_element[np.maximum(b.face, 0)]) | (
        a.face < 0
    )
    assert agree.mean() > 0.99


def test_statuses_under_a_low_confidence_alignment_are_marked_provisional(
    tmp_path: Path, reported: dict
) -> None:
    from bim_align.progress.records import read_elements_json, write_elements_json

    assert "Provisional" not in reported["md"]  # no confidence recorded by the hand-made run: no claim made
    run = make_progress_run(tmp_path)
    recs, meta = read_elements_json(run.progress_dir / "elements.json")
    meta["alignment_confidence"] = {"level": "low", "reasons": ["margin 0.002"], "statuses_provisional": True}
    write_elements_json(run.progress_dir / "elements.json", recs, meta)
    write_report(run.root, overlays=False, export=False)
    md = run.report_md.read_text()
    section = md.split("## Progress: what is built")[1]
    assert section.index(
        "**Provisional: the alignment's confidence is low (margin 0.002).**"
    ) < section.index("| status |")


def test_reasons_for_no_verdict_are_counted_and_worded() -> None:
    from bim_align.evaluate.progress_report import REASON_WORDS, reason_counts

    recs = records()
    hidden = next(r for r in recs if r.status == "not_visible")
    extra = [hidden.model_copy(update={"id": f"t{k}", "reason": "thin"}) for k in range(2)] + [
        hidden.model_copy(update={"id": "u", "reason": "unseen"})
    ]
    counts = reason_counts([*recs, *extra])
    assert list(counts)[:1] == ["unseen"] and counts["thin"] == 2
    assert set(REASON_WORDS) >= {"unseen", "no_evidence", "indistinct", "thin"}
    from typing import get_args

    from bim_align.progress.status import Reason

    assert set(get_args(Reason)) == set(REASON_WORDS)  # every reason has its words
