"""The site zoo: kinds and the validation split, determinism, and ground truth that matches the renders.

Every validation seed (1000-1011, one site per kind) is generated once at a tiny size; the checks
read the written files the way the pipeline does (the BIM through ``bim_align.io.bim``).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from bim_align.io.bim import read_mesh_file
from bim_align.synthetic import load_survey
from bim_align.synthetic.bim_file import UNIT_M
from bim_align.synthetic.config import SynthConfig
from bim_align.synthetic.generate import _CLASS_RGB
from bim_align.synthetic.zoo import (
    KIND_NAMES,
    KINDS,
    VALIDATION_SEEDS,
    ZOO_LABEL_NAMES,
    generate_zoo_survey,
    kind_of,
    make_zoo_site,
    split_of,
    zoo_site,
)

TINY = SynthConfig(
    n_images=4, width=128, height=96, atlas_size=256, supersample=1, n_correspondences_per_image=4, n_pairs=10
)
CLUTTER = ("scaffold", "crane", "container", "hut")


@pytest.fixture(scope="module")
def zoo(tmp_path_factory: pytest.TempPathFactory) -> dict[int, Path]:
    root = tmp_path_factory.mktemp("zoo")
    out = {}
    for seed in VALIDATION_SEEDS:
        generate_zoo_survey(root / f"s{seed}", seed, TINY)
        out[seed] = root / f"s{seed}"
    return out


def _scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(faces.astype(np.uint32)))
    return s


def _mesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    m = o3d.io.read_triangle_mesh(str(path))
    return np.asarray(m.vertices, np.float64), np.asarray(m.triangles, np.int64)


def _dist(scene: o3d.t.geometry.RaycastingScene, X: np.ndarray) -> np.ndarray:
    return scene.compute_distance(o3d.core.Tensor(X.astype(np.float32))).numpy().astype(np.float64)


def _bim_world(survey) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """(world vertices, faces, per-face element id, element ids) of the BIM file as the pipeline reads it."""
    m = read_mesh_file(survey.bim_path)
    M = survey.bim_to_world
    Vw = m.vertices @ M[:3, :3].T + M[:3, 3]
    return Vw, m.faces, np.array([m.element_ids[i] for i in m.face_element]), m.element_ids


def _centroids(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    return V[F].mean(axis=1)


def _design_from_world(survey) -> np.ndarray:
    spec = survey.site["zoo"]["spec"]
    yaw = np.radians(spec["yaw_deg"])
    W = np.eye(4)
    W[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    W[:3, 3] = spec["world_offset_m"]
    return np.linalg.inv(W)


def test_validation_seeds_cover_every_kind():
    specs = [zoo_site(s) for s in VALIDATION_SEEDS]
    assert sorted(s.kind for s in specs) == sorted(KIND_NAMES) and len(KINDS) == 12
    assert all(s.split == "validation" for s in specs)
    b = [s.building for s in specs]
    assert {s.fmt for s in specs} == {"obj", "ply", "glb"}
    assert {s.up_axis for s in specs} == {"Y", "Z"} and {s.units for s in specs} == {"mm", "cm", "m"}
    assert {x.structure for x in b} == {"concrete", "masonry", "steel"}
    assert {"square", "U", "T"} <= {x.shape for x in b if x.near_symmetric}
    assert {x.below for x in b} == {"none", "basement", "foundations"}
    assert any(x.n_levels > x.n_built for x in b) and any(x.facade_sides for x in b)
    assert {len(s.scaffold_sides) for s in specs} == {0, 1, 2}
    assert {m for s in specs for m, _ in s.cranes} == {"beside", "over"}
    assert any(s.containers_against[0] for s in specs) and any(s.huts[0] for s in specs)
    # A flat-roofed concrete frame with a textureless roof is among them.
    assert any(x.structure == "concrete" and x.n_built == x.n_levels and not x.facade_sides for x in b)
    assert split_of(999) == "tuning" and split_of(1012) == "extra"
    assert kind_of(5) == kind_of(17) and kind_of(1000) == KINDS[1000 % 12]


def test_zoo_site_is_deterministic_and_varies_within_its_kind():
    assert zoo_site(7).to_json() == zoo_site(7).to_json()
    a, b = make_zoo_site(zoo_site(7)), make_zoo_site(zoo_site(7))
    assert np.array_equal(a.site.vertices, b.site.vertices) and np.array_equal(
        a.site.face_material, b.site.face_material
    )
    # Same kind twelve seeds apart, different site.
    c = make_zoo_site(zoo_site(19))
    assert c.spec.kind == a.spec.kind and zoo_site(19).split == "tuning"
    assert c.site.vertices.shape != a.site.vertices.shape or not np.allclose(c.site.vertices, a.site.vertices)
    with pytest.raises(Exception, match="negative"):
        zoo_site(-1)


def test_same_seed_writes_identical_files(tmp_path):
    cfg = TINY.model_copy(update={"width": 96, "height": 72})
    a, b = tmp_path / "a", tmp_path / "b"
    generate_zoo_survey(a, 16, cfg)  # kind 4: a GLB
    generate_zoo_survey(b, 16, cfg)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert Path("bim/model.glb") in files
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_near_symmetric_footprints():
    for seed in VALIDATION_SEEDS:
        zs = make_zoo_site(zoo_site(seed))
        spec, zb = zs.spec.building, zs.building
        if not spec.near_symmetric:
            continue
        if spec.shape in ("U", "T"):
            assert np.array_equal(zb.cells, zb.cells[::-1]), spec.shape
            w = np.diff(zb.xs)
            assert np.abs(w - w[::-1]).max() < 0.15  # mirror bays a few centimetres apart
        else:
            ext = np.array([zb.xs[-1], zb.ys[-1]])
            assert ext.max() / ext.min() < 1.06


def test_layout_units_and_up_axis_as_declared(zoo):
    for d in zoo.values():
        s = load_survey(d)
        spec = s.site["zoo"]["spec"]
        assert s.bim_path.suffix == f".{spec['fmt']}" and s.bim_path.parent.name == "bim"
        # Like a user's mesh file: no site.json beside it to give units or up away.
        assert not (s.bim_path.parent / "site.json").exists()
        for name in (
            "images",
            "labels",
            "depth",
            "cameras.json",
            "correspondences.json",
            "asbuilt_building.ply",
            "site_mesh.ply",
        ):
            assert (d / name).exists(), name
        assert len(list((d / "images").iterdir())) == TINY.n_images
        m = read_mesh_file(s.bim_path)
        assert m.units == "unknown" and m.up_axis == ("y" if spec["fmt"] == "glb" else None)
        side = json.loads(s.bim_elements_path.read_text())
        assert len(m.element_ids) == len(side["elements"]) > 10  # the element sidecar lines up
        assert s.units == spec["units"] and s.up_axis == spec["up_axis"]
        M = s.bim_to_world
        scale = np.cbrt(np.linalg.det(M[:3, :3]))
        assert scale == pytest.approx(UNIT_M[s.units], rel=1e-9) and s.alpha == pytest.approx(100 * scale)
        R = M[:3, :3] / scale
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert np.allclose(R @ np.eye(3)["XYZ".index(s.up_axis)], [0, 0, 1], atol=1e-9)
        assert np.linalg.norm(m.vertices.mean(axis=0)) * scale > 100  # far from the file's origin
        assert s.site["label_names"] == {str(k): v for k, v in ZOO_LABEL_NAMES.items()}


def test_truth_maps_the_bim_onto_what_is_rendered(zoo):
    for seed, d in zoo.items():
        s = load_survey(d)
        Vw, F, fe, _ = _bim_world(s)
        hidden = set(s.site["bim_not_on_site"])
        on = np.array([e not in hidden for e in fe])
        A, AF = _mesh(s.asbuilt_mesh_path)
        asb = _scene(A, AF)
        # Every BIM vertex of an element on site lies on the as-built surface (deviations of mm to cm).
        v_on = np.unique(F[on])
        assert _dist(asb, Vw[v_on]).max() < 0.05, seed
        # What the renderer draws as building lies on the BIM through the truth (every pixel centre,
        # back-projected with its depth) ...
        bim_on = _scene(Vw, F[on])
        near = []
        for name, cam in s.cameras.items():
            dep, lab = s.depth(name), s.labels(name)
            v, u = np.nonzero(lab == s.label_id("building"))
            X = (
                (np.stack([u + 0.5, v + 0.5, np.ones(len(u))], 1) @ np.linalg.inv(cam.K).T) * dep[v, u, None]
                - cam.t
            ) @ cam.R
            near.append(_dist(bim_on, X) < 0.05)
        near = np.concatenate(near)
        facade_only = bool(s.site["zoo"]["spec"]["building"]["facade_sides"])
        assert len(near) > 500 and near.mean() > (0.15 if facade_only else 0.97), (seed, near.mean())
        # ... and the BIM's on-site faces are drawn: a point on them, projected with the true camera,
        # never lands on sky or on something behind it (but for silhouette pixels).
        rng = np.random.default_rng(seed)
        tri = Vw[F[on]]
        P = np.einsum("fk,fkd->fd", rng.dirichlet(np.ones(3), len(tri)), tri)
        see_through = n_in = 0
        for name, cam in s.cameras.items():
            uv, z = cam.project(P)
            ok = (
                (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
            )
            u, v = uv[ok].astype(int).T
            dep = s.depth(name)[v, u]
            n_in += int(ok.sum())
            see_through += int(np.sum((dep == 0) | (dep > z[ok] + 0.5)))
        assert see_through < 0.03 * n_in, (seed, see_through, n_in)
        corr = s.correspondences()["correspondences"]
        assert len(corr) >= 2 * TINY.n_images, seed
        M = s.bim_to_world
        for c in corr:
            uv, z = s.cameras[c["image"]].project(M[:3, :3] @ np.array(c["bim"]) + M[:3, 3])
            assert np.linalg.norm(uv[0] - c["pixel"]) < 1e-3 and z[0] > 0


def test_bim_only_parts_are_below_ground_or_not_built(zoo):
    seen_basement = seen_unbuilt = 0
    for seed, d in zoo.items():
        s = load_survey(d)
        Vw, F, fe, _ = _bim_world(s)
        roles = s.site["bim_element_roles"]
        hidden = set(s.site["bim_not_on_site"])
        assert hidden == {e for e, r in roles.items() if r in ("unbuilt", "basement", "foundation")}
        D = _design_from_world(s)
        Vd = Vw @ D[:3, :3].T + D[:3, 3]
        A, AF = _mesh(s.asbuilt_mesh_path)
        asb = _scene(A, AF)
        below = np.array([roles[e] in ("basement", "foundation") for e in fe])
        if below.any():
            seen_basement += 1
            # Below the ground (the site's ground surface is at z = -0.02 around the building) ...
            assert Vd[np.unique(F[below]), 2].max() < -0.3, seed
            lo = Vd[np.unique(F[below])].min(axis=0)
            hi = Vd[np.unique(F[below])].max(axis=0)
            asb_d = A @ D[:3, :3].T + D[:3, 3]
            if s.site["building"]["below_ground"]["kind"] == "basement":  # ... and larger than the footprint
                assert np.all(lo[:2] < asb_d.min(axis=0)[:2] - 1.0) and np.all(
                    hi[:2] > asb_d.max(axis=0)[:2] - 0.5
                )
            # ... and never visible: wherever it projects, something nearer is drawn.
            P = _centroids(Vw, F[below])
            for name, cam in s.cameras.items():
                uv, z = cam.project(P)
                ok = (
                    (z > 0)
                    & (uv[:, 0] >= 0)
                    & (uv[:, 0] < cam.width)
                    & (uv[:, 1] >= 0)
                    & (uv[:, 1] < cam.height)
                )
                u, v = uv[ok].astype(int).T
                assert np.all(s.depth(name)[v, u] < z[ok] - 0.2), (seed, name)
        unbuilt = np.array([roles[e] == "unbuilt" for e in fe])
        if unbuilt.any():
            seen_unbuilt += 1
            top = (A @ D[:3, :3].T + D[:3, 3])[:, 2].max()
            dist = _dist(asb, _centroids(Vw, F[unbuilt]))
            # Not in the scene: every such element reaches away from the as-built surface (it may
            # stand on the top slab), and it lies above what stands.
            for e in np.unique(fe[unbuilt]):
                assert dist[fe[unbuilt] == e].max() > 0.5, (seed, e)
            b = s.site["building"]
            assert b["n_levels_bim"] > b["n_levels_built"]
            assert (Vd[np.unique(F[unbuilt]), 2] > b["n_levels_built"] * b["storey_height_m"] - 0.05).all(), (
                seed
            )
            assert Vd[np.unique(F[unbuilt]), 2].max() > top + 2.0  # the BIM is taller than what stands
    assert seen_basement >= 2 and seen_unbuilt >= 2


def test_clutter_is_in_the_photos_not_in_the_bim(zoo):
    found = {k: 0 for k in CLUTTER}
    for seed, d in zoo.items():
        s = load_survey(d)
        Vw, F, _, _ = _bim_world(s)
        bim = _scene(Vw, F)
        V, SF = _mesh(s.site_mesh_path)
        col = np.asarray(o3d.io.read_triangle_mesh(str(s.site_mesh_path)).vertex_colors)
        for k in CLUTTER:
            rgb = np.array(_CLASS_RGB[k]) / 255.0
            tri = np.all(np.abs(col[SF[:, 0]] - rgb) < 1e-3, axis=1)
            if not tri.any():
                continue
            assert _dist(bim, _centroids(V, SF[tri])).min() > 0.01, (seed, k)
            lid = s.label_id(k)
            if any((s.labels(n) == lid).any() for n in s.image_names):
                found[k] += 1
        spec = s.site["zoo"]["spec"]
        if spec["scaffold_sides"]:
            assert len(s.site["zoo"]["clutter"]["scaffold"]) == len(spec["scaffold_sides"])
    assert all(v >= 1 for v in found.values()), found


def test_facade_only_bim_and_textureless_roof(zoo):
    for d in zoo.values():
        s = load_survey(d)
        spec = s.site["zoo"]["spec"]
        Vw, _F, _, _ = _bim_world(s)
        D = _design_from_world(s)
        Vd = Vw @ D[:3, :3].T + D[:3, 3]
        if spec["building"]["facade_sides"]:
            (side,) = spec["building"]["facade_sides"]
            axis, far = (1, side == 2) if side in (0, 2) else (0, side == 1)
            A, _ = _mesh(s.asbuilt_mesh_path)
            Ad = A @ D[:3, :3].T + D[:3, 3]
            edge = Ad[:, axis].max() if far else Ad[:, axis].min()
            assert np.abs(Vd[:, axis] - edge).max() < 1.0  # the BIM is one facade's depth
            assert np.ptp(Ad[:, axis]) > 8.0  # the building is whole
    # The flat roof is a nearly uniform surface: its pixels vary far less than the walls'.
    d = zoo[next(sd for sd in VALIDATION_SEEDS if zoo_site(sd).kind == "concrete-flat")]
    s = load_survey(d)
    D = _design_from_world(s)
    A, _ = _mesh(s.asbuilt_mesh_path)
    top = (A @ D[:3, :3].T + D[:3, 3])[:, 2].max()
    roof_hp, wall_hp = [], []
    for name, cam in s.cameras.items():
        img = cv2.imread(str(s.images_dir / name), cv2.IMREAD_GRAYSCALE).astype(np.float32)
        hp = np.abs(img - cv2.GaussianBlur(img, (0, 0), 1.5))
        dep = s.depth(name)
        bld = (
            cv2.erode((s.labels(name) == s.label_id("building")).astype(np.uint8), np.ones((5, 5), np.uint8))
            > 0
        )
        v, u = np.nonzero(bld)
        X = (
            (np.stack([u + 0.5, v + 0.5, np.ones(len(u))], 1) @ np.linalg.inv(cam.K).T) * dep[v, u, None]
            - cam.t
        ) @ cam.R
        zd = X @ D[2, :3] + D[2, 3]
        roof = np.abs(zd - (top - 3.0)) < 0.1  # the slab top (the overrun and parapet stand above it)
        roof_hp.append(hp[v[roof], u[roof]])
        wall_hp.append(hp[v[zd < top - 4.0], u[zd < top - 4.0]])
    roof_hp, wall_hp = np.concatenate(roof_hp), np.concatenate(wall_hp)
    assert len(roof_hp) > 200 and len(wall_hp) > 200
    # Medians: shadow edges (crane, parapet) cross the roof, but most of it is flat grey.
    assert np.median(roof_hp) < 0.4 * np.median(wall_hp), (np.median(roof_hp), np.median(wall_hp))
