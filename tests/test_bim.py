"""BIM ingestion: mesh files with scene transforms, sidecar element ids, the real Schependomlaan IFCs."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from bim_align.errors import InputError
from bim_align.io.bim import load_bim, mesh_area, read_bim, read_bim_files, read_mesh_file
from bim_align.io.config import BimConfig
from bim_align.io.ifc import read_ifc
from bim_align.run_folder import RunFolder

IFC_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ifc" / "schependomlaan"
needs_ifc = pytest.mark.skipif(not IFC_DIR.is_dir(), reason="Schependomlaan IFC files not present")


def test_glb_scene_is_flattened_with_node_transforms(tmp_path):
    a = trimesh.creation.box(extents=[2.0, 4.0, 6.0])
    b = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    T = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1])
    T[:3, 3] = [10.0, 0.0, 0.0]
    scene = trimesh.Scene()
    scene.add_geometry(a, node_name="wall", geom_name="wall_geom")
    scene.add_geometry(b, node_name="column", geom_name="column_geom", transform=T)
    path = tmp_path / "site.glb"
    scene.export(str(path))
    m = read_mesh_file(path, units="m")
    assert len(m.element_ids) == 2 and len(m.faces) == 24
    assert m.units == "m" and m.alpha_cm_per_unit == pytest.approx(100.0)
    col = m.element_ids.index("column")
    v = m.vertices[np.unique(m.faces[m.face_element == col])]
    np.testing.assert_allclose(v.mean(0), [10.0, 0.0, 0.0], atol=1e-6)
    assert mesh_area(m.vertices, m.faces) == pytest.approx(2 * (8 + 12 + 24) + 6, rel=1e-6)


def test_obj_with_synthetic_sidecar_and_site_units(tmp_path):
    box = trimesh.creation.box(extents=[3000.0, 2000.0, 1000.0])
    (tmp_path / "bim.obj").write_text(trimesh.exchange.obj.export_obj(box, include_normals=False))
    fe = ["w1"] * 6 + ["w2"] * 6
    (tmp_path / "bim_elements.json").write_text(
        json.dumps({"face_element": fe, "elements": {"w1": "wall", "w2": "slab"}})
    )
    (tmp_path / "site.json").write_text(
        json.dumps({"units": "mm", "alpha_cm_per_bim_unit": 0.1, "up_axis": "Y"})
    )
    m = read_mesh_file(tmp_path / "bim.obj")
    assert m.units == "mm" and m.alpha_cm_per_unit == pytest.approx(0.1)
    assert m.element_ids == ["w1", "w2"] and m.element_classes == ["wall", "slab"] and m.up_axis == "y"
    assert np.bincount(m.face_element).tolist() == [6, 6]
    # A class filter applies to mesh files as well.
    only = read_bim_files([tmp_path / "bim.obj"], BimConfig(include_classes=["slab"]))
    assert only.element_classes == ["slab"] and len(only.faces) == 6
    with pytest.raises(InputError, match="bim.obj"):
        read_bim_files([tmp_path / "bim.obj"], BimConfig(exclude_ids=["w1", "w2"]))


def test_bad_inputs_name_the_file(tmp_path):
    empty = tmp_path / "empty.ply"
    empty.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    with pytest.raises(InputError, match="empty.ply"):
        read_bim_files([empty], BimConfig())
    garbage = tmp_path / "broken.ifc"
    garbage.write_text("ISO-10303-21;\nthis is not a STEP file at all\n")
    with pytest.raises(InputError, match="broken.ifc"):
        read_bim_files([garbage], BimConfig())
    with pytest.raises(InputError, match="unsupported"):
        read_bim_files([tmp_path / "model.dwg"], BimConfig())


@needs_ifc
def test_schependomlaan_ifc_and_ifczip_merge_in_millimetres(tmp_path):
    t0 = time.perf_counter()
    run = RunFolder(tmp_path / "run")
    paths = [str(IFC_DIR / "YTONG-Kavel 01.ifc"), str(IFC_DIR / "ROOT-kalkzandsteen.ifczip")]
    art = load_bim(paths, BimConfig(), run)
    assert art.units == "mm" and art.alpha_cm_per_bim_unit == pytest.approx(0.1) and art.up_axis == "z"
    assert art.n_elements == 93 + 135
    for key in ("mesh", "npz", "elements"):
        assert art.path(key).is_file()
    m = read_bim(art)
    assert len(m.faces) == art.n_faces and m.face_element.max() == art.n_elements - 1
    assert all(len(g) == 22 for g in m.element_ids)  # IFC GlobalIds are 22 characters
    assert {"IfcBuildingElementPart", "IfcWallStandardCase", "IfcWall"} <= set(m.element_classes)
    # The block is about 22 m across and the walls about 2.6-12.6 m high: millimetres, not metres.
    extent = m.vertices.max(0) - m.vertices.min(0)
    assert 20_000 < extent[0] < 25_000 and 10_000 < extent[2] < 15_000
    # The two sub-models share one frame: YTONG's lot lies inside ROOT's footprint.
    el = np.asarray(m.element_classes)[m.face_element]
    ytong = m.vertices[np.unique(m.faces[el == "IfcBuildingElementPart"])]
    root = m.vertices[np.unique(m.faces[el != "IfcBuildingElementPart"])]
    assert np.all(ytong[:, :2].min(0) >= root[:, :2].min(0)) and np.all(
        ytong[:, :2].max(0) <= root[:, :2].max(0)
    )
    assert time.perf_counter() - t0 < 20


@needs_ifc
def test_ifc_filters_subclasses_ids_and_everything_removed():
    root = IFC_DIR / "ROOT-kalkzandsteen.ifczip"
    walls = read_ifc(root, include_classes=["IfcWall"])
    assert set(walls.element_classes) == {"IfcWall", "IfcWallStandardCase"}  # subclasses match
    drop = walls.element_ids[:5]
    fewer = read_ifc(root, include_classes=["IfcWall"], exclude_ids=drop)
    assert len(fewer.element_ids) == len(walls.element_ids) - 5 and not set(drop) & set(fewer.element_ids)
    with pytest.raises(InputError, match="ROOT-kalkzandsteen"):
        read_ifc(root, include_classes=["IfcDoor"])


@needs_ifc
def test_ifc_openings_are_cut():
    # GEELEN's slabs carry 48 IfcOpeningElements: cutting them removes volume from the slabs.
    path = IFC_DIR / "GEELEN-Breedplaat V1.ifc"

    def volume(m):  # closed solids: divergence theorem over the triangles
        v = m.vertices[m.faces]
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)

    import ifcopenshell

    f = ifcopenshell.open(str(path))
    voided = sorted({r.RelatingBuildingElement.GlobalId for r in f.by_type("IfcRelVoidsElement")})[:6]
    others = [p.GlobalId for p in f.by_type("IfcProduct") if p.GlobalId not in voided]
    cut = read_ifc(path, exclude_ids=others)  # only elements with openings: keeps the test fast
    uncut = read_ifc(path, exclude_ids=others, cut_openings=False)
    assert set(cut.element_ids) == set(voided)
    assert len(cut.element_ids) == len(uncut.element_ids)
    assert volume(cut) < volume(uncut) * 0.997  # measured 0.9932: six slabs with their holes
    assert len(cut.faces) > len(uncut.faces)  # the holes add side faces
