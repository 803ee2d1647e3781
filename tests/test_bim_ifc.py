"""IFC reading in every clone: a tiny IFC built here with ifcopenshell's API, read through ``bim_align.io.bim``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.ifc import (
    SLAB_DEPTH_M,
    WALL_HEIGHT_M,
    WALL_LENGTH_M,
    WALL_PITCH_M,
    WALL_THICKNESS_M,
    write_tiny_ifc,
)

from bim_align.io.bim import load_bim, mesh_area, read_bim, read_bim_file
from bim_align.io.config import BimConfig
from bim_align.run_folder import RunFolder


def _box_area(dx: float, dy: float, dz: float) -> float:
    return 2 * (dx * dy + dy * dz + dx * dz)


def test_ifc_walls_and_slab_keep_ids_classes_and_millimetres(tiny_ifc):
    m = read_bim_file(tiny_ifc.path, BimConfig())
    assert (
        m.units == "mm"
        and m.metres_per_unit == pytest.approx(0.001)
        and m.alpha_cm_per_unit == pytest.approx(0.1)
    )
    assert m.up_axis == "z"
    assert sorted(m.element_ids) == sorted(tiny_ifc.ids.values())
    assert dict(zip(m.element_ids, m.element_classes)) == {
        tiny_ifc.ids[n]: c for n, c in tiny_ifc.classes.items()
    }
    assert len(m.faces) == 12 * 4 and m.faces.dtype.kind == "i" and m.vertices.dtype == np.float64  # 4 boxes
    for name, gid in tiny_ifc.ids.items():
        k = m.element_ids.index(gid)
        f = m.faces[m.face_element == k]
        v = m.vertices[np.unique(f)] / 1000.0  # mm -> m
        if name == "slab":
            lo, hi = tiny_ifc.slab_extent_m()
        else:
            i = int(name[1:])
            lo = np.array([WALL_PITCH_M * i, 0.0, 0.0])
            hi = lo + [WALL_LENGTH_M, WALL_THICKNESS_M, WALL_HEIGHT_M]
        np.testing.assert_allclose(v.min(0), lo, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(v.max(0), hi, atol=1e-9, err_msg=name)
        assert mesh_area(m.vertices, f) / 1e6 == pytest.approx(_box_area(*(hi - lo)), rel=1e-9), name
    slab_lo, slab_hi = tiny_ifc.slab_extent_m()
    assert slab_hi[2] - slab_lo[2] == pytest.approx(SLAB_DEPTH_M)


def test_ifc_in_metres_is_not_rescaled(tmp_path):
    t = write_tiny_ifc(tmp_path / "m.ifc", n_walls=1, slab=False, prefix=None)
    m = read_bim_file(t.path, BimConfig())
    assert m.units == "m" and m.alpha_cm_per_unit == pytest.approx(100.0)
    np.testing.assert_allclose(m.vertices.max(0), [WALL_LENGTH_M, WALL_THICKNESS_M, WALL_HEIGHT_M], atol=1e-9)


def test_ifc_class_and_id_filters(tiny_ifc):
    walls = read_bim_file(tiny_ifc.path, BimConfig(include_classes=["IfcWall"]))
    assert set(walls.element_classes) == {"IfcWall"} and len(walls.element_ids) == 3
    no_w1 = read_bim_file(tiny_ifc.path, BimConfig(exclude_ids=[tiny_ifc.ids["w1"]]))
    assert tiny_ifc.ids["w1"] not in no_w1.element_ids and len(no_w1.element_ids) == 3


def test_load_bim_writes_the_float64_mesh_and_elements(tiny_ifc, tmp_path):
    run = RunFolder(tmp_path / "run")
    art = load_bim([str(tiny_ifc.path)], BimConfig(), run)
    assert art.units == "mm" and art.alpha_cm_per_bim_unit == pytest.approx(0.1) and art.n_elements == 4
    assert art.summary["classes"] == {"IfcWall": 3, "IfcSlab": 1}
    el = json.loads(art.path("elements").read_text())
    assert el["units"] == "mm" and sorted(el["ids"]) == sorted(tiny_ifc.ids.values())
    back = read_bim(art)
    direct = read_bim_file(tiny_ifc.path, BimConfig())
    np.testing.assert_array_equal(back.vertices, direct.vertices)
    np.testing.assert_array_equal(back.faces, direct.faces)
    assert back.element_ids == direct.element_ids and back.element_classes == direct.element_classes
