"""Per-element progress (issue 17) on a known scene: a tiny IFC built here with ifcopenshell, an
as-built scene ray-cast from an orbit of cameras (depth maps and the dense cloud come from it),
with one column removed, one wall shifted by 6 cm along its normal and one element enclosed in a
column where no camera can see it."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from bim_align.align import sim3
from bim_align.artifacts import AlignmentArtifact, BuildingCloudArtifact
from bim_align.cameras import Camera
from bim_align.geometry import look_at
from bim_align.io.bim import load_bim
from bim_align.io.config import BimConfig
from bim_align.priors.synthetic_inputs import write_colmap_text
from bim_align.progress.bim_frame import LAS_BUILDING, LAS_GROUND, read_las
from bim_align.progress.config import ProgressConfig
from bim_align.progress.ifc_progress import PSET_NAME, MapConversion, ensure_owner, write_progress_ifc
from bim_align.progress.records import CSV_COLUMNS, read_elements_json
from bim_align.progress.stage import run_progress
from bim_align.progress.status import ElementProgress
from bim_align.reconstruct.dense import read_ply_points, write_ply
from bim_align.run_folder import RunFolder
from bim_align.synthetic.building import box_mesh
from bim_align.synthetic.trajectory import intrinsics

# name -> (IFC class, lo, hi) in metres (the IFC is written in millimetres)
ELEMENTS = {
    "Slab": ("IfcSlab", (0.0, 0.0, -0.3), (10.0, 8.0, 0.0)),
    "C1": ("IfcColumn", (1.0, 1.0, 0.0), (1.6, 1.6, 3.0)),
    "C2": ("IfcColumn", (8.4, 1.0, 0.0), (9.0, 1.6, 3.0)),
    "C3": ("IfcColumn", (1.0, 6.4, 0.0), (1.6, 7.0, 3.0)),
    "C4": ("IfcColumn", (8.4, 6.4, 0.0), (9.0, 7.0, 3.0)),
    "W1": ("IfcWall", (3.0, 7.5, 0.0), (7.0, 7.8, 3.0)),
    "Pipe": ("IfcBuildingElementProxy", (1.15, 1.15, 0.5), (1.45, 1.45, 2.0)),
}
REMOVED = "C3"
SHIFTED, SHIFT_M = "W1", np.array([0.0, 0.06, 0.0])
HIDDEN = "Pipe"
EXPECTED = {
    "Slab": "built",
    "C1": "built",
    "C2": "built",
    "C3": "not_built",
    "C4": "built",
    "W1": "deviating",
    "Pipe": "not_visible",
}
# SfM frame = SFM_FROM_WORLD (metres); BIM frame = millimetres
SFM_FROM_WORLD = sim3.sim3_matrix(
    0.37,
    np.array([[np.cos(0.7), -np.sin(0.7), 0], [np.sin(0.7), np.cos(0.7), 0], [0, 0, 1.0]]),
    np.array([2.0, -1.0, 0.5]),
)
BIM_TO_SFM = SFM_FROM_WORLD @ np.diag([0.001, 0.001, 0.001, 1.0])


def write_ifc(path: Path, schema: str = "IFC4") -> None:
    import ifcopenshell
    from ifcopenshell.api import aggregate, context, geometry, root, spatial, unit

    f = ifcopenshell.file(schema=schema)
    ensure_owner(f)
    project = root.create_entity(f, ifc_class="IfcProject", name="Progress test")
    unit.assign_unit(f, units=[unit.add_si_unit(f, unit_type="LENGTHUNIT", prefix="MILLI")])
    model = context.add_context(f, context_type="Model")
    body = context.add_context(
        f, context_type="Model", context_identifier="Body", target_view="MODEL_VIEW", parent=model
    )
    site = root.create_entity(f, ifc_class="IfcSite", name="Site")
    building = root.create_entity(f, ifc_class="IfcBuilding", name="Building")
    storey = root.create_entity(f, ifc_class="IfcBuildingStorey", name="Level 1")
    aggregate.assign_object(f, products=[site], relating_object=project)
    aggregate.assign_object(f, products=[building], relating_object=site)
    aggregate.assign_object(f, products=[storey], relating_object=building)
    for name, (cls, lo, hi) in ELEMENTS.items():
        el = root.create_entity(f, ifc_class=cls, name=name)
        v, faces = box_mesh(np.array(lo), np.array(hi))
        rep = geometry.add_mesh_representation(f, context=body, vertices=[v.tolist()], faces=[faces.tolist()])
        geometry.edit_object_placement(f, product=el)
        geometry.assign_representation(f, product=el, representation=rep)
        spatial.assign_container(f, products=[el], relating_structure=storey)
    f.write(str(path))


def asbuilt_mesh() -> tuple[np.ndarray, np.ndarray]:
    """The as-built scene in metres: the BIM without the removed element, the shifted one moved, a ground."""
    verts, faces, n = [], [], 0
    for name, (_, lo, hi) in ELEMENTS.items():
        if name == REMOVED:
            continue
        v, f = box_mesh(np.array(lo), np.array(hi))
        if name == SHIFTED:
            v = v + SHIFT_M
        verts.append(v)
        faces.append(f + n)
        n += len(v)
    g = 40.0
    verts.append(np.array([[-g, -g, -0.3], [g, -g, -0.3], [g, g, -0.3], [-g, g, -0.3]]))
    faces.append(np.array([[0, 1, 2], [0, 2, 3]]) + n)
    return np.vstack(verts), np.vstack(faces)


def survey(n_views: int = 16, width: int = 160, height: int = 120) -> list[Camera]:
    """An oblique orbit in the SfM frame."""
    K = intrinsics(width, height, 60.0)
    centre_w = np.array([5.0, 4.0, 1.5])
    cams = []
    for k in range(n_views):
        az = 2 * np.pi * k / n_views
        C = centre_w + 12.0 * np.array([np.cos(az) * np.cos(0.6), np.sin(az) * np.cos(0.6), np.sin(0.6)])
        cam_w = Camera(f"{k:04d}.jpg", K.copy(), look_at(C, centre_w), width, height)
        cams.append(sim3.transform_camera(cam_w, SFM_FROM_WORLD))
    return cams


def render_depth(
    cams: list[Camera], V_sfm: np.ndarray, F: np.ndarray, noise: float, seed: int = 0
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """z-depth maps and the back-projected cloud (with Gaussian noise along the rays), SfM frame."""
    from bim_align.progress.visibility import ElementRaycaster

    caster = ElementRaycaster(V_sfm, F)
    rng = np.random.default_rng(seed)
    depth, cloud = {}, []
    for cam in cams:
        u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
        t, prim = caster.first_hits(o, d)
        t = np.where(prim >= 0, t + rng.normal(0, noise, len(t)), np.nan)
        z = t * (d @ cam.R[2])
        depth[cam.name] = np.nan_to_num(z, nan=0.0).reshape(cam.height, cam.width).astype(np.float32)
        cloud.append((o + t[:, None] * d)[prim >= 0])
    return depth, np.vstack(cloud)


@pytest.fixture(scope="module")
def scene(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("progress")
    ifc = tmp / "model.ifc"
    write_ifc(ifc)
    run = RunFolder(tmp / "run")
    bim = load_bim([str(ifc)], BimConfig(), run)
    V, F = asbuilt_mesh()
    V_sfm = sim3.apply(SFM_FROM_WORLD, V)
    cams = survey()
    depth, cloud = render_depth(cams, V_sfm, F, noise=0.005 * 0.37)
    rng = np.random.default_rng(1)
    write_colmap_text(
        run.sfm_dir, {c.name: c for c in cams}, cloud[rng.choice(len(cloud), 300, replace=False)], depth
    )
    run.dense_dir.mkdir(parents=True, exist_ok=True)
    colors = np.full((len(cloud), 3), 128, np.uint8)
    write_ply(run.dense_ply, cloud, colors)
    (run.dense_dir / "depth").mkdir()
    for name, d in depth.items():
        np.save(run.dense_dir / "depth" / f"{Path(name).stem}.npy", d)
    # The ground plane in the SfM frame (normal up, towards the cameras), as the building stage gives it.
    n = SFM_FROM_WORLD[:3, :3] @ np.array([0, 0, 1.0]) / 0.37
    p0 = sim3.apply(SFM_FROM_WORLD, np.array([0, 0, -0.3]))
    plane = [*n.tolist(), float(-n @ p0)]
    above = cloud @ n + plane[3] > 0.05 * 0.37
    write_ply(run.building_ply, cloud[above], colors[above])
    building = BuildingCloudArtifact(
        run_dir=str(run.root), n_points=int(above.sum()), eps=0.1 * 0.37, ground_plane=plane
    )
    align = AlignmentArtifact(run_dir=str(run.root), bim_to_sfm=BIM_TO_SFM.tolist(), scale=0.37e-3)
    cfg = ProgressConfig(n_samples=20_000, min_views=2)
    art = run_progress(run, bim, align, cfg, building=building)
    return {"run": run, "art": art, "ifc": ifc, "cloud": cloud, "cams": cams, "bim": bim}


def _by_name(run: RunFolder) -> dict:
    records, _ = read_elements_json(run.progress_dir / "elements.json")
    return {r.name: r for r in records}


def test_statuses_on_known_scene(scene: dict) -> None:
    recs = _by_name(scene["run"])
    assert {n: r.status for n, r in recs.items()} == EXPECTED
    # The removed column is visible but seen through: free space, not a hole.
    c3 = recs[REMOVED]
    assert c3.visible_fraction > 0.3 and c3.supported_fraction < 0.15 and c3.free_space_fraction > 0.5
    assert recs[HIDDEN].visible_fraction == 0.0
    for name in ("Slab", "C1", "C2", "C4"):
        assert recs[name].supported_fraction > 0.9, name
        assert recs[name].deviation_cm.offset < 1.0, name


def test_shifted_wall_deviation_in_cm(scene: dict) -> None:
    w = _by_name(scene["run"])[SHIFTED]
    # Shifted 6 cm along +y (its normal): the fitted offset recovers it in BIM axes, in cm.
    assert w.deviation_cm.offset == pytest.approx(6.0, abs=0.5)
    assert w.deviation_cm.offset_vector[1] == pytest.approx(6.0, abs=0.5)
    assert abs(w.deviation_cm.offset_vector[2]) < 0.5
    assert w.n_points > 100


def test_elements_json_and_csv_schema(scene: dict) -> None:
    run = scene["run"]
    doc = json.loads((run.progress_dir / "elements.json").read_text())
    assert doc["units"]["deviation"] == "cm" and doc["units"]["bim"] == "mm"
    assert doc["counts"] == {"built": 4, "deviating": 1, "partial": 0, "not_built": 1, "not_visible": 1}
    assert np.allclose(np.asarray(doc["sfm_to_bim"]) @ BIM_TO_SFM, np.eye(4), atol=1e-9)
    required = {
        "id",
        "name",
        "ifc_class",
        "storey",
        "status",
        "visible_fraction",
        "supported_fraction",
        "deviation_cm",
        "n_points",
    }
    for r in doc["elements"]:
        assert required <= set(r)
        assert set(r["deviation_cm"]) >= {"median", "p95"}
        assert len(r["id"]) == 22  # IFC GlobalId
        assert r["storey"] == "Level 1"
    classes = {r["name"]: r["ifc_class"] for r in doc["elements"]}
    assert classes["C1"] == "IfcColumn" and classes["Pipe"] == "IfcBuildingElementProxy"
    with open(run.progress_dir / "elements.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == CSV_COLUMNS
    assert {r["name"]: r["status"] for r in rows} == EXPECTED
    w = next(r for r in rows if r["name"] == SHIFTED)
    assert float(w["offset_cm"]) == pytest.approx(6.0, abs=0.5)


def test_las_in_bim_coordinates(scene: dict) -> None:
    run, cloud = scene["run"], scene["cloud"]
    P, cls = read_las(run.bim_frame_dir / "asbuilt.laz")
    assert len(P) == len(cloud)
    # Every point maps back to its BIM position (mm), within the 1 mm LAS resolution.
    expect = sim3.apply(sim3.invert_sim3(BIM_TO_SFM), cloud)
    assert np.abs(P - expect).max() < 1.0
    # A point on the top of column C1 (world (1.3, 1.3, 3.0) m) is there in millimetres.
    k = np.argmin(np.linalg.norm(expect - np.array([1300.0, 1300.0, 3000.0]), axis=1))
    assert np.linalg.norm(P[k] - [1300.0, 1300.0, 3000.0]) < 100.0
    assert set(np.unique(cls)) <= {1, LAS_GROUND, LAS_BUILDING}
    z = P[:, 2]
    assert (cls[z < -290] == LAS_GROUND).mean() > 0.95  # the ground (z = -300 mm)
    assert (cls[z > 500] == LAS_BUILDING).mean() > 0.95
    ply = run.bim_frame_dir / "asbuilt.ply"
    from bim_align.reconstruct.dense import read_ply_points

    assert np.abs(read_ply_points(ply)[0] - expect).max() < 1e-6


def test_cameras_in_bim_coordinates(scene: dict) -> None:
    from bim_align.io.colmap import read_sparse_model

    cams_b = read_sparse_model(scene["run"].bim_frame_dir / "sfm").cameras
    M = sim3.invert_sim3(BIM_TO_SFM)
    for cam in scene["cams"]:
        assert np.allclose(cams_b[cam.name].center, sim3.apply(M, cam.center), atol=1e-6)


def test_progress_ifc_carries_the_pset(scene: dict) -> None:
    import ifcopenshell
    import ifcopenshell.util.element

    run = scene["run"]
    f = ifcopenshell.open(str(run.progress_dir / "progress.ifc"))
    recs = {r.id: r for r in read_elements_json(run.progress_dir / "elements.json")[0]}
    elements = [e for e in f.by_type("IfcElement") if e.Representation is not None]
    assert len(elements) == len(ELEMENTS)
    for el in elements:
        pset = ifcopenshell.util.element.get_psets(el)[PSET_NAME]
        rec = recs[el.GlobalId]
        assert pset["Status"] == EXPECTED[el.Name] == rec.status
        assert pset["SurveyDate"] == scene["art"].summary["survey_date"]
        assert pset["VisibleFraction"] == pytest.approx(rec.visible_fraction)
        assert pset["SupportedFraction"] == pytest.approx(rec.supported_fraction)
        assert pset["PointCount"] == rec.n_points
    w = next(e for e in elements if e.Name == SHIFTED)
    assert ifcopenshell.util.element.get_psets(w)[PSET_NAME]["OffsetCm"] == pytest.approx(6.0, abs=0.5)


def test_artifact_names_the_outputs(scene: dict) -> None:
    art = scene["art"]
    for key in ("elements_json", "elements_csv", "progress", "asbuilt_laz", "asbuilt_ply", "transform_json"):
        assert art.path(key).is_file(), key
    assert art.summary["counts"]["not_built"] == 1
    assert art.summary["bim_frame"]["n_cameras"] == 16


def test_elements_glb_holds_the_statuses_and_the_building_points(scene: dict) -> None:
    import trimesh

    run = scene["run"]
    glb = trimesh.load(scene["art"].path("elements_glb"))
    records, meta = read_elements_json(run.progress_dir / "elements.json")
    assert meta["bim_up"] == [0.0, 0.0, 1.0]  # an IFC is Z-up
    assert set(glb.geometry) == {r.status for r in records} | {"asbuilt"}
    by_status = glb.metadata.get("elements_by_status") or {}
    for st in {r.status for r in records}:
        assert sorted(by_status[st]) == sorted(r.id for r in records if r.status == st), st
    n_building = len(read_ply_points(run.building_ply)[0])
    assert len(glb.geometry["asbuilt"].vertices) == n_building  # below glb_max_points: all of them


@pytest.mark.parametrize("schema", ["IFC4", "IFC2X3"])
def test_progress_ifc_schemas_and_map_conversion(tmp_path: Path, schema: str) -> None:
    import ifcopenshell
    import ifcopenshell.util.element

    src = tmp_path / "m.ifc"
    write_ifc(src, schema=schema)
    f = ifcopenshell.open(str(src))
    cols = [e for e in f.by_type("IfcColumn")]
    recs = [
        ElementProgress(
            id=c.GlobalId, status="built", visible_fraction=0.5, supported_fraction=0.9, n_points=12
        )
        for c in cols
    ]
    mc = MapConversion(crs_name="EPSG:28992", eastings=187000.0, northings=428000.0, orthogonal_height=12.0)
    info = write_progress_ifc(src, tmp_path / "p.ifc", recs, "2026-12-01", mc)
    g = ifcopenshell.open(str(tmp_path / "p.ifc"))
    assert info["assessed"] == len(cols) and info["not_assessed"] == 3  # slab, wall, proxy
    for el in g.by_type("IfcElement"):
        pset = ifcopenshell.util.element.get_psets(el)[PSET_NAME]
        assert pset["Status"] == ("built" if el.is_a("IfcColumn") else "not_assessed")
        assert pset["SurveyDate"] == "2026-12-01"
    if schema == "IFC4":
        m = g.by_type("IfcMapConversion")[0]
        assert (m.Eastings, m.Northings, m.OrthogonalHeight) == (187000.0, 428000.0, 12.0)
        assert m.TargetCRS.Name == "EPSG:28992" and info["map_conversion"]
    else:  # IFC2X3 has no IfcMapConversion; every new rooted entity has an owner history
        assert not info["map_conversion"]
        assert all(p.OwnerHistory is not None for p in g.by_type("IfcPropertySet"))
    # Written again over its own output, the set is updated, not duplicated.
    recs2 = [r.model_copy(update={"status": "deviating"}) for r in recs]
    write_progress_ifc(tmp_path / "p.ifc", tmp_path / "q.ifc", recs2, "2026-12-08")
    h = ifcopenshell.open(str(tmp_path / "q.ifc"))
    col = h.by_type("IfcColumn")[0]
    sets = [
        r.RelatingPropertyDefinition
        for r in col.IsDefinedBy
        if r.is_a("IfcRelDefinesByProperties") and r.RelatingPropertyDefinition.Name == PSET_NAME
    ]
    assert len(sets) == 1
    assert ifcopenshell.util.element.get_psets(col)[PSET_NAME]["Status"] == "deviating"
    assert json.dumps(info)  # plain data for the artifact summary


def test_statuses_carry_the_alignments_confidence(scene: dict, tmp_path: Path) -> None:
    """A status is only as good as its alignment: elements.json and every element's pset say how good."""
    import ifcopenshell
    import ifcopenshell.util.element

    from bim_align.align.alignment_file import alignment_path
    from bim_align.progress.stage import alignment_confidence

    run = scene["run"]
    _, meta = read_elements_json(run.progress_dir / "elements.json")
    # The scene has no alignment.json: no confidence recorded, so the statuses are provisional.
    assert meta["alignment_confidence"] == {"level": "unknown", "reasons": [], "statuses_provisional": True}
    f = ifcopenshell.open(str(run.progress_dir / "progress.ifc"))
    for el in f.by_type("IfcElement"):
        if el.Representation is not None:
            assert ifcopenshell.util.element.get_psets(el)[PSET_NAME]["AlignmentConfidence"] == "unknown"

    other = RunFolder(tmp_path / "r")
    p = alignment_path(other)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(
        json.dumps({"bim_to_sfm": np.eye(4).tolist(), "confidence": {"level": "low", "reasons": ["margin"]}})
    )
    assert alignment_confidence(other) == {
        "level": "low",
        "reasons": ["margin"],
        "statuses_provisional": True,
    }
    p.write_text(
        json.dumps({"bim_to_sfm": np.eye(4).tolist(), "confidence": {"level": "high", "reasons": []}})
    )
    assert alignment_confidence(other)["statuses_provisional"] is False


def test_the_3dgs_stages_can_leave_out_exactly_the_elements_read_not_built(scene: dict) -> None:
    """``progress.stage.not_built_faces`` (``coarse/fine.leave_out_not_built``): at the true pose the faces
    it drops are the removed column's, every one of them; when more of the BIM's area reads unbuilt than
    it may drop (a wrong start pose), it drops nothing and says why."""
    from bim_align.io.bim import read_bim
    from bim_align.progress.stage import not_built_faces

    bim = scene["bim"]
    mesh = read_bim(bim)
    ids = json.loads(bim.path("elements").read_text())["ids"]
    names = {r.id: r.name for r in _by_name(scene["run"]).values()}
    removed = [k for k, i in enumerate(ids) if names.get(str(i)) == REMOVED]
    drop, info = not_built_faces(scene["run"], bim, BIM_TO_SFM, min_area_fraction=0.0)
    assert info["not_built_elements"] == 1 and "kept_all" not in info, info
    assert np.array_equal(drop, np.isin(mesh.face_element, removed))
    # The guard: more than max_area_fraction of the BIM's area read unbuilt (a wrong pose) drops nothing.
    share = info["area_fraction"]
    assert 0 < share < 0.2
    drop, info = not_built_faces(
        scene["run"], bim, BIM_TO_SFM, max_area_fraction=share / 2, min_area_fraction=0
    )
    assert not drop.any() and "kept_all" in info, info
    # ... and when less than min_area_fraction reads unbuilt (scattered misreadings, not an unbuilt part)
    drop, info = not_built_faces(scene["run"], bim, BIM_TO_SFM, min_area_fraction=2 * share)
    assert not drop.any() and "less than" in info["kept_all"], info
