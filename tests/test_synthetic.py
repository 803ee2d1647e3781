"""The synthetic survey generator: layout, determinism, exact ground truth, visibility, timing."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from bim_align.config import resolve_config
from bim_align.errors import InputError
from bim_align.synthetic import load_survey
from bim_align.synthetic.config import SynthConfig
from bim_align.synthetic.generate import generate_survey
from bim_align.synthetic.site import make_site
from bim_align.synthetic.trajectory import neighbour_angles_deg, view_graph_components

TINY = SynthConfig(n_images=4, width=160, height=120, atlas_size=512, n_correspondences_per_image=4)

EXPECTED = [
    "images",
    "labels",
    "depth",
    "bim.obj",
    "bim_elements.json",
    "site.json",
    "cameras.json",
    "asbuilt_building.ply",
    "site_mesh.ply",
    "correspondences.json",
]


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float, dict]:
    out = tmp_path_factory.mktemp("synth") / "quick0"
    cfg = resolve_config("quick", None).synth
    t = time.perf_counter()
    info = generate_survey(out, seed=0, cfg=cfg, preset="quick")
    return out, time.perf_counter() - t, info


def _read_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    v, f = [], []
    for line in path.read_text().splitlines():
        if line.startswith("v "):
            v.append([float(x) for x in line.split()[1:4]])
        elif line.startswith("f "):
            f.append([int(x) - 1 for x in line.split()[1:4]])
    return np.array(v), np.array(f)


def _scene(path: Path) -> o3d.t.geometry.RaycastingScene:
    m = o3d.io.read_triangle_mesh(str(path))
    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(m))
    return s


def _cast(scene: o3d.t.geometry.RaycastingScene, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    rays = np.concatenate([o, d], 1).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)


def test_quick_layout_and_timing(quick):
    out, wall, info = quick
    for name in EXPECTED:
        assert (out / name).exists(), name
    s = load_survey(out)
    assert len(s.cameras) == info["n_images"] == 24
    assert sorted(p.name for p in s.images_dir.iterdir()) == sorted(s.cameras)
    img = cv2.imread(str(s.images_dir / "0000.jpg"))
    assert img.shape == (240, 320, 3)
    assert s.labels("0000.jpg").shape == (240, 320) and s.depth("0000").dtype == np.float32
    # 60 s is the target on two idle cores (measured about 15 s of CPU); the machine is shared.
    assert wall < 120, f"quick survey took {wall:.1f} s"
    site = json.loads((out / "site.json").read_text())
    assert site["alpha_cm_per_bim_unit"] == s.alpha == {"mm": 0.1, "cm": 1.0}[s.units]
    assert "building" in s.label_names.values() and s.label_names[0] == "sky"


def test_bim_file_and_frames(quick):
    out, _, _ = quick
    s = load_survey(out)
    v, f = _read_obj(s.bim_path)
    el = s.bim_elements()
    assert len(el["face_element"]) == len(f) < 20000
    classes = set(el["elements"].values())
    assert {"IfcSlab", "IfcColumn", "IfcWall", "IfcStair"} <= classes
    assert set(el["face_element"]) == set(el["elements"])
    M = s.bim_to_world
    scale = np.cbrt(np.linalg.det(M[:3, :3]))
    assert scale == pytest.approx(s.alpha / 100.0, rel=1e-9)  # metres per BIM unit
    R = M[:3, :3] / scale
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-9)
    up_b = np.eye(3)[{"Y": 1, "Z": 2}[s.up_axis]]
    assert np.allclose(R @ up_b, [0, 0, 1], atol=1e-9)
    # The BIM origin is far from the building (hundreds of metres).
    assert np.linalg.norm(v.mean(axis=0)) * scale > 100
    # The as-built mesh is the BIM through bim_to_world plus deviations of a few mm to cm.
    a = o3d.io.read_triangle_mesh(str(s.asbuilt_mesh_path))
    vw = v @ M[:3, :3].T + M[:3, 3]
    dev = np.linalg.norm(np.asarray(a.vertices) - vw, axis=1)
    assert len(dev) == len(v) and 0.001 < np.median(dev) < 0.03 and dev.max() < 0.08
    extent = vw.max(axis=0) - vw.min(axis=0)
    assert 15 < max(extent[:2]) < 45


def test_correspondences_reproject_and_are_visible(quick):
    out, _, _ = quick
    s = load_survey(out)
    data = s.correspondences()
    corr = data["correspondences"]
    assert data["alpha_cm_per_bim_unit"] == s.alpha
    per_image = {n: 0 for n in s.cameras}
    for c in corr:
        per_image[c["image"]] += 1
    assert len(corr) >= 4 * len(s.cameras) and min(per_image.values()) >= 3
    site_scene, bld_scene = _scene(s.site_mesh_path), _scene(s.asbuilt_mesh_path)
    M = s.bim_to_world
    diag = json.loads((out / "site.json").read_text())["building_scale_m"]
    errs = []
    for c in corr:
        cam = s.cameras[c["image"]]
        Xw = M[:3, :3] @ np.array(c["bim"]) + M[:3, 3]
        uv, z = cam.project(Xw)
        errs.append(np.linalg.norm(uv[0] - c["pixel"]))
        assert z[0] > 0 and 0 <= c["pixel"][0] < cam.width and 0 <= c["pixel"][1] < cam.height
        o, d = cam.rays(np.array([c["pixel"]]))
        dist = np.linalg.norm(Xw - cam.center)
        t_site, t_bld = _cast(site_scene, o, d)[0], _cast(bld_scene, o, d)[0]
        # Visible: the first surface along the ray (clutter included) is the building, at the point.
        assert abs(t_site - t_bld) < 1e-3 * dist, c
        assert abs(t_bld - dist) < 0.005 * diag, c
        lab = s.labels(c["image"])
        u, v = int(c["pixel"][0]), int(c["pixel"][1])
        assert np.all(lab[v - 1 : v + 2, u - 1 : u + 2] == s.label_id("building")), c
    assert max(errs) < 0.01
    pairs = data["pairs"]
    assert len(pairs) == 30
    d = [np.linalg.norm(M[:3, :3] @ np.array(p["bim"]) + M[:3, 3] - np.array(p["asbuilt"])) for p in pairs]
    # Picking noise (2 cm RMS) plus the as-built deviation of a few mm to cm.
    assert 0.005 < float(np.sqrt(np.mean(np.square(d)))) < 0.06


def test_labels_and_depth_match_the_meshes(quick):
    out, _, _ = quick
    s = load_survey(out)
    site_scene, bld_scene = _scene(s.site_mesh_path), _scene(s.asbuilt_mesh_path)
    rng = np.random.default_rng(0)
    b_id, sky_id = s.label_id("building"), s.label_id("sky")
    n_building = 0
    for name in s.image_names[::6]:
        cam = s.cameras[name]
        px = np.stack([rng.integers(0, cam.width, 200), rng.integers(0, cam.height, 200)], 1)
        o, d = cam.rays(px + 0.5)
        t = _cast(site_scene, o, d)
        tb = _cast(bld_scene, o, d)
        z = t * (d @ cam.R[2])  # ray length to z-depth
        depth, lab = s.depth(name)[px[:, 1], px[:, 0]], s.labels(name)[px[:, 1], px[:, 0]]
        hit = np.isfinite(t)
        assert np.all((lab == sky_id) == ~hit) and np.all(depth[~hit] == 0)
        assert np.allclose(depth[hit], z[hit], rtol=1e-4, atol=1e-3)
        is_b = hit & np.isclose(t, tb, rtol=1e-5)
        assert np.all((lab == b_id) == is_b)
        n_building += int(is_b.sum())
    assert n_building > 100


def test_cameras_neighbours_and_framing(quick):
    out, _, _ = quick
    s = load_survey(out)
    poses = [c.cam_from_world for c in s.cameras.values()]
    ang = neighbour_angles_deg(poses)
    assert ang.max() < 15.0, ang
    # Not only a close neighbour each: the whole survey is one chain of views < 15 degrees apart.
    assert view_graph_components(poses, 15.0) == 1
    # Oblique UAV views: every camera above the building, looking down.
    for c in s.cameras.values():
        assert c.R[2, 2] < -0.3 and c.center[2] > 15
    # No camera sits inside or right against an object.
    assert min(float(s.depth(n)[s.depth(n) > 0].min()) for n in s.image_names) > 5.0
    # The building is in every photo, a good share of the frame.
    frac = [np.mean(s.labels(n) == s.label_id("building")) for n in s.image_names]
    assert min(frac) > 0.1, frac


def test_same_seed_byte_identical_other_seed_differs(tmp_path):
    a = tmp_path / "a"
    b = tmp_path / "b"
    c = tmp_path / "c"
    generate_survey(a, seed=3, cfg=TINY)
    generate_survey(b, seed=3, cfg=TINY)
    generate_survey(c, seed=4, cfg=TINY)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert len(files) == 7 + 3 * TINY.n_images
    for f in files:
        assert (a / f).read_bytes() == (b / f).read_bytes(), f
    for f in ["bim.obj", "images/0000.jpg", "depth/0000.npy", "correspondences.json", "site.json"]:
        assert (a / f).read_bytes() != (c / f).read_bytes(), f


def test_seeds_vary_footprint_units_and_up_axis():
    sites = [make_site(seed) for seed in range(4)]
    assert {s.units for s in sites} == {"mm", "cm"}
    assert {s.up_axis for s in sites} == {"Y", "Z"}
    prints = {
        (
            s.building.footprint_cells.shape,
            s.building.footprint_cells.tobytes(),
            round(float(s.building.xs[-1]), 3),
        )
        for s in sites
    }
    assert len(prints) == 4
    for s in sites:
        cells = s.building.footprint_cells
        # Asymmetric: the occupancy differs from its mirror images (the core breaks the rest).
        assert not (np.array_equal(cells, cells[::-1]) and np.array_equal(cells, cells[:, ::-1]))
        assert s.faces.max() < len(s.vertices)


def test_regenerating_clears_the_folder_and_refuses_foreign_folders(tmp_path):
    out = tmp_path / "s"
    generate_survey(out, seed=1, cfg=TINY)
    (out / "images" / "stale.jpg").write_bytes(b"old")
    generate_survey(out, seed=1, cfg=TINY)
    assert not (out / "images" / "stale.jpg").exists()
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a synthetic survey"):
        generate_survey(foreign, seed=1, cfg=TINY)
    assert (foreign / "notes.txt").read_text() == "keep me"
    with pytest.raises(InputError):
        load_survey(foreign)


def test_config_rejects_unusable_surveys():
    from pydantic import ValidationError

    for bad in ({"n_images": 2}, {"supersample": 0}, {"orbit_fraction": 0.0}, {"width": 8}):
        with pytest.raises(ValidationError):
            SynthConfig(**bad)


def test_texture_atlases_do_not_repeat():
    import cv2 as _cv2

    from bim_align.synthetic.textures import make_atlases

    def peak(g: np.ndarray) -> float:
        """Highest normalised autocorrelation of the high-passed image away from zero lag."""
        g = g - _cv2.GaussianBlur(g, (0, 0), 6)
        F = np.fft.fft2(g)
        ac = np.fft.fftshift(np.real(np.fft.ifft2(F * np.conj(F))))
        ac /= ac.max()
        c, r = g.shape[0] // 2, 12
        ac[c - r : c + r + 1, c - r : c + r + 1] = -1
        return float(ac.max())

    atlases = make_atlases(np.random.default_rng(0), ["building", "ground", "tree", "container"], 512)
    for name, a in atlases.items():
        assert peak(a.image.mean(axis=2)) < 0.2, name
    tiled = np.tile(atlases["building"].image[:64, :64].mean(axis=2), (8, 8))
    assert peak(tiled) > 0.9  # the measure does see a periodic texture
    # Different classes use different atlases (walls and ground once shared one: false matches).
    assert not np.allclose(
        atlases["building"].image[:256, :256], atlases["ground"].image[:256, :256], atol=0.05
    )


def test_cli_synth_writes_a_loadable_survey(tmp_path, capsys):
    from bim_align.cli import main

    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps({"synth": TINY.model_dump()}))
    out = tmp_path / "cli"
    assert main(["synth", "--out", str(out), "--seed", "2", "--preset", "quick", "--config", str(cfg)]) == 0
    info = json.loads(capsys.readouterr().out)
    s = load_survey(out)
    assert info["n_images"] == len(s.cameras) == TINY.n_images
    assert s.seed == 2 and s.preset == "quick" and s.up_axis == "Y" and s.units == "mm"
