"""The generator's given-BIM path (``bim_align.synthetic.from_bim``) on a tiny IFC built in the test."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from helpers.ifc import WALL_HEIGHT_M, write_tiny_ifc

from bim_align.errors import InputError
from bim_align.io.bim import read_bim_files
from bim_align.io.config import BimConfig
from bim_align.synthetic.config import SynthConfig
from bim_align.synthetic.from_bim import (
    bim_design_elements,
    choose_removed,
    choose_removed_assemblies,
    design_from_bim,
    generate_bim_survey,
    ids_outside_box,
    ifc_assemblies,
    top_exposed,
)
from bim_align.synthetic.survey import load_survey

TINY = SynthConfig(n_images=4, width=64, height=48, atlas_size=256, supersample=1, n_pairs=4)


def _world(survey, X):
    T = survey.bim_to_world
    return X @ T[:3, :3].T + T[:3, 3]


def test_survey_of_a_given_ifc_leaves_the_removed_wall_off_site(tmp_path):
    tiny = write_tiny_ifc(tmp_path / "tiny.ifc", n_walls=3, slab=True)
    gone = tiny.ids["w1"]
    summary = generate_bim_survey(tmp_path / "s", [tiny.path], removed_ids=[gone], seed=3, cfg=TINY)
    assert summary["n_images"] == 4 and summary["n_elements"] == 4
    survey = load_survey(tmp_path / "s")
    site = survey.site
    assert site["bim_not_on_site"] == [gone]
    assert site["bim_element_roles"] == {tiny.ids[n]: tiny.classes[n] for n in tiny.ids}
    assert site["units"] == "mm" and site["alpha_cm_per_bim_unit"] == pytest.approx(0.1)
    # The BIM is the input file, unchanged, and reads back as the same elements.
    assert survey.bim_path.read_bytes() == tiny.path.read_bytes()
    mesh = read_bim_files([survey.bim_path], BimConfig.model_validate(site["bim_config"]))
    assert sorted(mesh.element_ids) == sorted(tiny.ids.values())

    # The truth maps each built element of the BIM onto the rendered as-built (within its small
    # deviation), and nothing of the site's building lies where the removed wall is.
    asb = trimesh.load(survey.asbuilt_mesh_path, process=False)
    tree_pts = np.asarray(asb.vertices, np.float64)
    for k, eid in enumerate(mesh.element_ids):
        V = _world(survey, mesh.vertices[np.unique(mesh.faces[mesh.face_element == k])])
        d = np.linalg.norm(V[:, None] - tree_pts[None], axis=2).min(axis=1)
        if eid == gone:
            # Its top edge (3 m up, above the slab and the other walls' ends) has no as-built vertex.
            top = V[V[:, 2] > V[:, 2].min() + 0.9 * WALL_HEIGHT_M]
            assert np.linalg.norm(top[:, None] - tree_pts[None], axis=2).min() > 0.05
        else:
            assert d.max() < 0.05, eid
    assert len(asb.faces) == 12 * 3  # two walls and the slab, boxes of 12 triangles

    # The building is rendered and labelled in the photos.
    labels = np.stack([survey.labels(n) for n in survey.image_names])
    assert (labels == survey.label_id("building")).mean() > 0.01
    # Correspondences only on standing elements, at their exact projections.
    corr = survey.correspondences()["correspondences"]
    assert corr
    for c in corr:
        u, v = survey.cameras[c["image"]].project(_world(survey, np.array([c["bim"]])))[0][0]
        assert (u, v) == pytest.approx(c["pixel"], abs=1e-6)


def test_design_frame_and_the_element_pickers(tmp_path):
    tiny = write_tiny_ifc(tmp_path / "tiny.ifc", n_walls=3, slab=True)
    mesh = read_bim_files([tiny.path], BimConfig())
    D = design_from_bim(mesh)
    X = mesh.vertices @ D[:3, :3].T + D[:3, 3]
    assert X.min(axis=0) == pytest.approx(np.zeros(3), abs=1e-9)  # lowest point on z = 0, positive quadrant
    assert np.ptp(X[:, 2]) == pytest.approx(3.3, abs=1e-6)  # metres: 0.3 m slab + 3 m walls
    elements = bim_design_elements(mesh, D)
    by_name = {v: k for k, v in tiny.ids.items()}
    names = [by_name[e.id] for e in elements]
    # The walls stand on the slab: only they are open to the sky.
    assert sorted(names[k] for k in top_exposed(elements)) == ["w0", "w1", "w2"]
    picked = choose_removed(elements, 2, seed=1)
    assert len(picked) == 2 and all(by_name[i].startswith("w") for i in picked)
    assert picked == choose_removed(elements, 2, seed=1)
    with pytest.raises(InputError, match="at most"):
        choose_removed(elements, 4, seed=1)
    # A box around the first wall (mm) keeps it and drops the others.
    out = ids_outside_box(mesh, [-100, -100, -500], [2600, 300, 3100])
    assert sorted(by_name[i] for i in out) == ["slab", "w1", "w2"]


def test_refuses_unknown_ids_and_units(tmp_path):
    tiny = write_tiny_ifc(tmp_path / "tiny.ifc", n_walls=2, slab=False)
    with pytest.raises(InputError, match="not elements of"):
        generate_bim_survey(tmp_path / "s", [tiny.path], removed_ids=["nope"], cfg=TINY)
    with pytest.raises(InputError, match="at least one standing"):
        generate_bim_survey(tmp_path / "s", [tiny.path], removed_ids=list(tiny.ids.values()), cfg=TINY)
    inch = write_tiny_ifc(tmp_path / "dm.ifc", n_walls=1, slab=False, prefix="DECI")
    with pytest.raises(InputError, match="units 'dm'"):
        design_from_bim(read_bim_files([inch.path], BimConfig()))
    assert not (tmp_path / "s").exists()  # refused before anything was written


def _aggregate(path, names: list[str], tiny) -> str:
    """Make the named walls the parts of one IfcElementAssembly (as a wall is made of block courses)."""
    import ifcopenshell
    import ifcopenshell.api.aggregate
    import ifcopenshell.api.root

    f = ifcopenshell.open(str(path))
    asm = ifcopenshell.api.root.create_entity(f, ifc_class="IfcElementAssembly", name="wall of parts")
    ifcopenshell.api.aggregate.assign_object(
        f, relating_object=asm, products=[f.by_guid(tiny.ids[n]) for n in names]
    )
    f.write(str(path))
    return asm.GlobalId


def test_whole_assemblies_are_left_off_site(tmp_path):
    tiny = write_tiny_ifc(tmp_path / "tiny.ifc", n_walls=3, slab=True)
    asm = _aggregate(tiny.path, ["w0", "w1", "w2"], tiny)
    parts = sorted(tiny.ids[n] for n in ("w0", "w1", "w2"))
    groups = ifc_assemblies([tiny.path])
    assert groups == {asm: parts}
    ids = list(tiny.ids.values())
    assert choose_removed_assemblies(groups, ids, 1, seed=0) == {asm: parts}
    with pytest.raises(InputError, match="ask for fewer"):
        choose_removed_assemblies(groups, ids[:2], 1, seed=0)  # a part is not in the BIM
    generate_bim_survey(tmp_path / "s", [tiny.path], n_removed_assemblies=1, seed=0, cfg=TINY)
    site = load_survey(tmp_path / "s").site
    assert site["bim_not_on_site"] == parts
    assert site["bim_removed_assemblies"] == {asm: parts}
    assert asm not in site["bim_element_roles"]  # the assembly has no geometry of its own
