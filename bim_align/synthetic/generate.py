"""Write a synthetic construction-site survey with ground truth (the ``bim-align synth`` command).

Folder layout (the shared contract): images/, labels/, depth/, bim.obj, bim_elements.json,
site.json, cameras.json, asbuilt_building.ply, site_mesh.ply, correspondences.json.
Every random choice comes from one seed, JSON is written with sorted keys and JPEG/PNG through
OpenCV, so the same seed gives byte-identical files.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.synthetic.annotate import farthest_point_order, visible_features
from bim_align.synthetic.config import PRESETS, SynthConfig
from bim_align.synthetic.raycast import build_scene, render_view
from bim_align.synthetic.site import LABEL_NAMES, Site, make_site
from bim_align.synthetic.textures import make_atlases
from bim_align.synthetic.trajectory import intrinsics, survey_poses

GENERATOR_VERSION = 1
SURVEY_MARKER = "site.json"
BIM_DECIMALS = 4
"""Decimals of the BIM file's coordinates (0.1 um in mm); annotations use the written values."""


def _dump_json(path: Path, obj: object) -> None:
    path.write_text(json.dumps(obj, sort_keys=True, indent=1) + "\n")


def _write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, header: list[str]) -> None:
    lines = [f"# {h}" for h in header]
    lines += [f"v {x:.{BIM_DECIMALS}f} {y:.{BIM_DECIMALS}f} {z:.{BIM_DECIMALS}f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY (float32 xyz, optional uchar rgb per vertex, int32 triangles)."""
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(vertices)}",
            "property float x", "property float y", "property float z"]
    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
        vdt += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    v = np.zeros(len(vertices), dtype=vdt)
    v["x"], v["y"], v["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if colors is not None:
        v["red"], v["green"], v["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    f = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = faces
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def _prepare_out_dir(out: Path) -> None:
    """Create ``out`` empty. An existing folder is cleared only if it is empty or a survey."""
    if out.exists():
        if not out.is_dir():
            raise InputError(f"synthetic survey output {out} is a file; give a folder path")
        if any(out.iterdir()) and not (out / SURVEY_MARKER).is_file():
            raise InputError(f"synthetic survey output {out} exists and is not a synthetic survey (no "
                             f"{SURVEY_MARKER}); give an empty or new folder so nothing else is deleted")
        shutil.rmtree(out)
    out.mkdir(parents=True)


_CLASS_RGB = {"building": (150, 150, 145), "ground": (120, 100, 80), "tree": (40, 110, 40), "car": (60, 60, 200),
              "container": (190, 90, 40), "crane": (230, 190, 20), "fence": (160, 160, 160),
              "material": (130, 100, 70)}


def generate_survey(out_dir: str | Path, seed: int = 0, cfg: SynthConfig | None = None,
                    preset: str = "quick") -> dict:
    """Generate the survey of site ``seed`` into ``out_dir`` (cleared first); returns a summary.

    Without ``cfg`` the preset's generator settings are used.
    """
    if cfg is None:
        if preset not in PRESETS:
            raise InputError(f"unknown synthetic preset {preset!r}; choose one of {', '.join(PRESETS)}")
        cfg = SynthConfig(**PRESETS[preset].get("synth", {}))
    t_start = time.perf_counter()
    out = Path(out_dir)
    _prepare_out_dir(out)
    for sub in ("images", "labels", "depth"):
        (out / sub).mkdir()

    site: Site = make_site(seed, cfg.deviation_sigma_m)
    ss = np.random.SeedSequence([seed, 7919])
    r_tex, r_cam, r_img, r_ann = (np.random.default_rng(s) for s in ss.spawn(4))

    # --- the BIM file, in its own units and axes --------------------------------------------
    b = site.building
    bv, bf, owner = b.mesh()
    bim_v = np.round(bv @ site.B_from_D[:3, :3].T + site.B_from_D[:3, 3], BIM_DECIMALS)
    _write_obj(out / "bim.obj", bim_v, bf,
               [f"BIM-Align synthetic site {seed}", f"units {site.units}", f"up {site.up_axis}"])
    _dump_json(out / "bim_elements.json", {
        "face_element": [b.elements[k].id for k in owner],
        "elements": {e.id: e.ifc_class for e in b.elements},
    })
    bim_to_world = site.bim_to_world
    D_from_W = np.linalg.inv(site.W_from_D)
    asb_world = site.to_world(site.asbuilt_vertices)
    write_ply(out / "asbuilt_building.ply", asb_world, bf)
    rgb = np.zeros((len(site.vertices), 3), np.uint8)
    rgb[site.faces.ravel()] = np.array([_CLASS_RGB[LABEL_NAMES[int(c)]] for c in site.face_label])[
        np.repeat(np.arange(len(site.faces)), 3)]
    write_ply(out / "site_mesh.ply", site.to_world(site.vertices), site.faces, rgb)

    # --- cameras ------------------------------------------------------------------------------
    K = intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    vfov = 2 * np.degrees(np.arctan(0.5 * cfg.height / K[1, 1]))
    lo, hi = site.asbuilt_vertices.min(axis=0), site.asbuilt_vertices.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    poses_d = survey_poses(r_cam, cfg.n_images, centre, radius, vfov, cfg.orbit_fraction, cfg.elevation_deg,
                           cfg.pass_elevation_step_deg)
    names = [f"{i:04d}.jpg" for i in range(len(poses_d))]
    cams = {}
    for name, P in zip(names, poses_d):
        cfw = P @ D_from_W
        cams[name] = Camera(name, K.copy(), cfw, cfg.width, cfg.height, "PINHOLE",
                            [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    _dump_json(out / "cameras.json", {"cameras": [cams[n].to_json() for n in names]})

    # --- annotation candidates --------------------------------------------------------------
    # Candidate features: the true corners of every element, deduplicated on the written BIM value.
    cand_d, cand_owner = [], []
    for k, e in enumerate(b.elements):
        cand_d.append(e.corners)
        cand_owner.append(np.full(len(e.corners), k))
    cand_d = np.concatenate(cand_d)
    cand_owner = np.concatenate(cand_owner)
    cand_b = np.round(cand_d @ site.B_from_D[:3, :3].T + site.B_from_D[:3, 3], BIM_DECIMALS)
    _, first = np.unique(cand_b, axis=0, return_index=True)
    first = np.sort(first)
    cand_b, cand_owner = cand_b[first], cand_owner[first]
    cand_w = cand_b @ bim_to_world[:3, :3].T + bim_to_world[:3, 3]
    cand_dd = cand_w @ D_from_W[:3, :3].T + D_from_W[:3, 3]
    diag = float(np.linalg.norm(hi - lo))
    disc = cfg.disc_px * cfg.width / 320.0
    building_id = next(k for k, v in LABEL_NAMES.items() if v == "building")
    corr: list[dict] = []
    # --- renders --------------------------------------------------------------------------------
    atlases = make_atlases(r_tex, [LABEL_NAMES[i] for i in sorted(LABEL_NAMES) if i != 0], cfg.atlas_size)
    sr = build_scene(site)
    sun_az = r_tex.uniform(0, 2 * np.pi)
    sun_el = np.radians(r_tex.uniform(35, 60))
    sun = np.array([np.cos(sun_az) * np.cos(sun_el), np.sin(sun_az) * np.cos(sun_el), np.sin(sun_el)])
    sky = (np.array([0.78, 0.83, 0.90]), np.array([0.45, 0.60, 0.85]))
    img_seeds = r_img.integers(0, 2**63, len(names))
    for name, P, s_img in zip(names, poses_d, img_seeds):
        col, lab, depth = render_view(sr, atlases, K, P, cfg.width, cfg.height, cfg.supersample, sun, sky)
        ri = np.random.default_rng(int(s_img))
        gain = 1.0 + ri.uniform(-cfg.exposure_jitter, cfg.exposure_jitter)
        img = np.clip(gain * col, 0, 1) ** (1 / 1.2) * 255.0
        img = img + ri.normal(0, cfg.noise_sigma, img.shape)
        img8 = np.clip(np.round(img), 0, 255).astype(np.uint8)
        _, buf = cv2.imencode(".jpg", img8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        stem = Path(name).stem
        (out / "images" / name).write_bytes(buf.tobytes())
        _, buf = cv2.imencode(".png", lab)
        (out / "labels" / f"{stem}.png").write_bytes(buf.tobytes())
        np.save(out / "depth" / f"{stem}.npy", depth)
        vis, uv = visible_features(sr, K, P, lab, depth, cand_dd, cfg.visibility_tol_rel * diag, disc,
                                   cfg.disc_depth_rel, building_id)
        idx = np.flatnonzero(vis)
        pick = idx[farthest_point_order(r_ann, uv[idx], cfg.n_correspondences_per_image)]
        # Exact pixels through the written matrices (what a consumer reading the files computes).
        uvw = cams[name].project(cand_w[pick])[0]
        for j, px in zip(pick, uvw):
            corr.append({"image": name, "pixel": [float(px[0]), float(px[1])], "bim": [float(x) for x in cand_b[j]]})

    pair_idx = farthest_point_order(r_ann, cand_dd, cfg.n_pairs)
    pairs = []
    for j in pair_idx:
        T = site.element_deviation[cand_owner[j]]
        asb = site.to_world((T[:3, :3] @ cand_dd[j] + T[:3, 3])[None])[0]
        # Isotropic picking noise with an RMS 3D error of pair_noise_m.
        asb = asb + r_ann.normal(0, cfg.pair_noise_m / np.sqrt(3), 3)
        pairs.append({"bim": [float(x) for x in cand_b[j]], "asbuilt": [float(x) for x in asb]})
    _dump_json(out / "correspondences.json", {"alpha_cm_per_bim_unit": site.alpha, "correspondences": corr,
                                              "pairs": pairs})

    dev = np.linalg.norm(site.asbuilt_vertices - bv, axis=1)
    _dump_json(out / "site.json", {
        "seed": seed, "preset": preset, "generator_version": GENERATOR_VERSION,
        "bim_to_world": bim_to_world.tolist(), "alpha_cm_per_bim_unit": site.alpha, "units": site.units,
        "up_axis": site.up_axis, "world_up": [0.0, 0.0, 1.0],
        "label_names": {str(k): v for k, v in LABEL_NAMES.items()},
        "depth_invalid_value": 0.0, "depth_kind": "z-depth in metres along the camera's optical axis",
        "correspondence_pixels": "exact projection of bim_to_world @ bim through the true camera",
        "building": b.info, "building_scale_m": float(np.linalg.norm(hi - lo)),
        "asbuilt_deviation_m": {"mean": float(dev.mean()), "max": float(dev.max())},
        "sun_direction_world": (site.W_from_D[:3, :3] @ sun).tolist(),
        "n_images": len(names), "image_size": [cfg.width, cfg.height],
        "n_bim_faces": len(bf), "n_site_faces": len(site.faces),
    })
    return {"out_dir": str(out), "seed": seed, "preset": preset, "n_images": len(names),
            "width": cfg.width, "height": cfg.height, "units": site.units, "up_axis": site.up_axis,
            "alpha_cm_per_bim_unit": site.alpha, "footprint": b.shape, "n_bim_faces": len(bf),
            "n_correspondences": len(corr), "n_pairs": len(pairs),
            "wall_s": round(time.perf_counter() - t_start, 2)}
