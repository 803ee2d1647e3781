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
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.synthetic.annotate import farthest_point_order, visible_features
from bim_align.synthetic.bim_file import BIM_DECIMALS, write_obj, write_ply
from bim_align.synthetic.building import Building, Element
from bim_align.synthetic.config import PRESETS, SynthConfig
from bim_align.synthetic.raycast import build_scene, render_view
from bim_align.synthetic.site import LABEL_NAMES, Site, make_site
from bim_align.synthetic.textures import make_atlases
from bim_align.synthetic.trajectory import intrinsics, survey_poses

GENERATOR_VERSION = 1
SURVEY_MARKER = "site.json"
_write_obj = write_obj


def _dump_json(path: Path, obj: object) -> None:
    path.write_text(json.dumps(obj, sort_keys=True, indent=1) + "\n")


def _prepare_out_dir(out: Path) -> None:
    """Create ``out`` empty. An existing folder is cleared only if it is empty or a survey."""
    if out.exists():
        if not out.is_dir():
            raise InputError(f"synthetic survey output {out} is a file; give a folder path")
        if any(out.iterdir()) and not (out / SURVEY_MARKER).is_file():
            raise InputError(
                f"synthetic survey output {out} exists and is not a synthetic survey (no "
                f"{SURVEY_MARKER}); give an empty or new folder so nothing else is deleted"
            )
        shutil.rmtree(out)
    out.mkdir(parents=True)


_CLASS_RGB = {
    "building": (150, 150, 145),
    "ground": (120, 100, 80),
    "tree": (40, 110, 40),
    "car": (60, 60, 200),
    "container": (190, 90, 40),
    "crane": (230, 190, 20),
    "fence": (160, 160, 160),
    "material": (130, 100, 70),
    "scaffold": (200, 200, 210),
    "hut": (90, 160, 200),
}


@dataclass
class BimPlan:
    """What a survey's BIM file holds and how it is written.

    ``elements`` are in the design frame; ``built`` says which of them stand on site (only their
    corners are annotated, moved by their as-built ``deviation``); ``quantise`` maps BIM-unit
    coordinates to the values the written file stores, so annotations use what a reader reads.
    """

    elements: list[Element]
    deviation: np.ndarray
    """[E,4,4] rigid as-built deviation of each element (design frame)."""
    built: np.ndarray
    """[E] bool."""
    file_name: str
    """BIM file path relative to the survey folder."""
    elements_file: str
    """Per-face element sidecar (``bim_elements.json`` format) relative to the survey folder."""
    write: Callable[[Path, np.ndarray, np.ndarray], None]
    """(path, vertices in BIM units [V,3], faces [F,3]) -> writes the file."""
    quantise: Callable[[np.ndarray], np.ndarray]

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices [V,3], faces [F,3], face element index [F]) in the design frame."""
        return Building(
            self.elements, np.zeros((0, 0), bool), np.zeros(0), np.zeros(0), "", 0, 0.0, (0, 0)
        ).mesh()


@dataclass
class SurveyPlan:
    """Everything ``write_survey`` needs besides the scene: BIM, seeds, layout and extra truth."""

    seed: int
    preset: str
    bim: BimPlan
    rngs: tuple[np.random.Generator, ...]
    """(texture, camera, image noise, annotation) generators."""
    label_names: dict[int, str]
    atlas_names: list[str]
    poses: Callable[..., list[np.ndarray]]
    """(rng, n_images, centre, radius, vfov_deg, cfg) -> cam_from_design matrices."""
    site_info: dict
    """Extra site.json entries (the building description under "building", zoo truth, ...)."""
    summary: dict
    """Extra entries of the returned summary."""


def orbit_poses(
    rng: np.random.Generator, n: int, centre: np.ndarray, radius: float, vfov: float, cfg: SynthConfig
) -> list[np.ndarray]:
    """The base generator's UAV trajectory: an oblique orbit plus straight passes."""
    return survey_poses(
        rng, n, centre, radius, vfov, cfg.orbit_fraction, cfg.elevation_deg, cfg.pass_elevation_step_deg
    )


def resolve_synth_config(cfg: SynthConfig | None, preset: str) -> SynthConfig:
    if cfg is not None:
        return cfg
    if preset not in PRESETS:
        raise InputError(f"unknown synthetic preset {preset!r}; choose one of {', '.join(PRESETS)}")
    return SynthConfig(**PRESETS[preset].get("synth", {}))


def generate_survey(
    out_dir: str | Path, seed: int = 0, cfg: SynthConfig | None = None, preset: str = "quick"
) -> dict:
    """Generate the survey of site ``seed`` into ``out_dir`` (cleared first); returns a summary.

    Without ``cfg`` the preset's generator settings are used.
    """
    cfg = resolve_synth_config(cfg, preset)
    t_start = time.perf_counter()
    out = Path(out_dir)
    _prepare_out_dir(out)
    site: Site = make_site(seed, cfg.deviation_sigma_m)
    ss = np.random.SeedSequence([seed, 7919])
    b = site.building
    header = [f"BIM-Align synthetic site {seed}", f"units {site.units}", f"up {site.up_axis}"]
    bim = BimPlan(
        b.elements,
        site.element_deviation,
        np.ones(len(b.elements), bool),
        "bim.obj",
        "bim_elements.json",
        lambda path, v, f: _write_obj(path, v, f, header),
        lambda x: np.round(x, BIM_DECIMALS),
    )
    plan = SurveyPlan(
        seed,
        preset,
        bim,
        tuple(np.random.default_rng(s) for s in ss.spawn(4)),
        LABEL_NAMES,
        [LABEL_NAMES[i] for i in sorted(LABEL_NAMES) if i != 0],
        orbit_poses,
        {"building": b.info},
        {"footprint": b.shape},
    )
    return write_survey(out, site, plan, cfg, t_start)


def write_survey(out: Path, site: Site, plan: SurveyPlan, cfg: SynthConfig, t_start: float) -> dict:
    """Render, annotate and write the survey of ``site`` into the (prepared, empty) folder ``out``."""
    seed, preset, bim = plan.seed, plan.preset, plan.bim
    for sub in ("images", "labels", "depth"):
        (out / sub).mkdir()
    r_tex, r_cam, r_img, r_ann = plan.rngs

    # --- the BIM file, in its own units and axes --------------------------------------------
    bv, bf, owner = bim.mesh()
    bim_v = bim.quantise(bv @ site.B_from_D[:3, :3].T + site.B_from_D[:3, 3])
    (out / bim.file_name).parent.mkdir(parents=True, exist_ok=True)
    bim.write(out / bim.file_name, bim_v, bf)
    _dump_json(
        out / bim.elements_file,
        {
            "face_element": [bim.elements[k].id for k in owner],
            "elements": {e.id: e.ifc_class for e in bim.elements},
        },
    )
    bim_to_world = site.bim_to_world
    D_from_W = np.linalg.inv(site.W_from_D)
    asb_world = site.to_world(site.asbuilt_vertices)
    write_ply(out / "asbuilt_building.ply", asb_world, site.faces[: site.n_building_faces])
    rgb = np.zeros((len(site.vertices), 3), np.uint8)
    rgb[site.faces.ravel()] = np.array([_CLASS_RGB[plan.label_names[int(c)]] for c in site.face_label])[
        np.repeat(np.arange(len(site.faces)), 3)
    ]
    write_ply(out / "site_mesh.ply", site.to_world(site.vertices), site.faces, rgb)

    # --- cameras ------------------------------------------------------------------------------
    K = intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    vfov = 2 * np.degrees(np.arctan(0.5 * cfg.height / K[1, 1]))
    lo, hi = site.asbuilt_vertices.min(axis=0), site.asbuilt_vertices.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    poses_d = plan.poses(r_cam, cfg.n_images, centre, radius, vfov, cfg)
    names = [f"{i:04d}.jpg" for i in range(len(poses_d))]
    cams = {}
    for name, P in zip(names, poses_d):
        cfw = P @ D_from_W
        cams[name] = Camera(
            name, K.copy(), cfw, cfg.width, cfg.height, "PINHOLE", [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
        )
    _dump_json(out / "cameras.json", {"cameras": [cams[n].to_json() for n in names]})

    # --- annotation candidates --------------------------------------------------------------
    # Candidate features: the true corners of every element standing on site, deduplicated on the
    # written BIM value.
    cand_d, cand_owner = [], []
    for k, e in enumerate(bim.elements):
        if not bim.built[k]:
            continue
        cand_d.append(e.corners)
        cand_owner.append(np.full(len(e.corners), k))
    cand_d = np.concatenate(cand_d)
    cand_owner = np.concatenate(cand_owner)
    cand_b = bim.quantise(cand_d @ site.B_from_D[:3, :3].T + site.B_from_D[:3, 3])
    _, first = np.unique(cand_b, axis=0, return_index=True)
    first = np.sort(first)
    cand_b, cand_owner = cand_b[first], cand_owner[first]
    cand_w = cand_b @ bim_to_world[:3, :3].T + bim_to_world[:3, 3]
    cand_dd = cand_w @ D_from_W[:3, :3].T + D_from_W[:3, 3]
    diag = float(np.linalg.norm(hi - lo))
    disc = cfg.disc_px * cfg.width / 320.0
    building_id = next(k for k, v in plan.label_names.items() if v == "building")
    corr: list[dict] = []
    # --- renders --------------------------------------------------------------------------------
    atlases = make_atlases(r_tex, plan.atlas_names, cfg.atlas_size)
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
        vis, uv = visible_features(
            sr,
            K,
            P,
            lab,
            depth,
            cand_dd,
            cfg.visibility_tol_rel * diag,
            disc,
            cfg.disc_depth_rel,
            building_id,
        )
        idx = np.flatnonzero(vis)
        pick = idx[farthest_point_order(r_ann, uv[idx], cfg.n_correspondences_per_image)]
        # Exact pixels through the written matrices (what a consumer reading the files computes).
        uvw = cams[name].project(cand_w[pick])[0]
        for j, px in zip(pick, uvw):
            corr.append(
                {"image": name, "pixel": [float(px[0]), float(px[1])], "bim": [float(x) for x in cand_b[j]]}
            )

    pair_idx = farthest_point_order(r_ann, cand_dd, cfg.n_pairs)
    pairs = []
    for j in pair_idx:
        T = bim.deviation[cand_owner[j]]
        asb = site.to_world((T[:3, :3] @ cand_dd[j] + T[:3, 3])[None])[0]
        # Isotropic picking noise with an RMS 3D error of pair_noise_m.
        asb = asb + r_ann.normal(0, cfg.pair_noise_m / np.sqrt(3), 3)
        pairs.append({"bim": [float(x) for x in cand_b[j]], "asbuilt": [float(x) for x in asb]})
    _dump_json(
        out / "correspondences.json",
        {"alpha_cm_per_bim_unit": site.alpha, "correspondences": corr, "pairs": pairs},
    )

    dev = np.linalg.norm(
        np.concatenate(
            [
                e.vertices @ bim.deviation[k][:3, :3].T + bim.deviation[k][:3, 3]
                for k, e in enumerate(bim.elements)
                if bim.built[k]
            ]
        )
        - np.concatenate([e.vertices for k, e in enumerate(bim.elements) if bim.built[k]]),
        axis=1,
    )
    _dump_json(
        out / "site.json",
        {
            "seed": seed,
            "preset": preset,
            "generator_version": GENERATOR_VERSION,
            "bim_to_world": bim_to_world.tolist(),
            "alpha_cm_per_bim_unit": site.alpha,
            "units": site.units,
            "up_axis": site.up_axis,
            "world_up": [0.0, 0.0, 1.0],
            "label_names": {str(k): v for k, v in plan.label_names.items()},
            "depth_invalid_value": 0.0,
            "depth_kind": "z-depth in metres along the camera's optical axis",
            "correspondence_pixels": "exact projection of bim_to_world @ bim through the true camera",
            "building_scale_m": float(np.linalg.norm(hi - lo)),
            "asbuilt_deviation_m": {"mean": float(dev.mean()), "max": float(dev.max())},
            "sun_direction_world": (site.W_from_D[:3, :3] @ sun).tolist(),
            "n_images": len(names),
            "image_size": [cfg.width, cfg.height],
            "n_bim_faces": len(bf),
            "n_site_faces": len(site.faces),
            **plan.site_info,
        },
    )
    return {
        "out_dir": str(out),
        "seed": seed,
        "preset": preset,
        "n_images": len(names),
        "width": cfg.width,
        "height": cfg.height,
        "units": site.units,
        "up_axis": site.up_axis,
        "alpha_cm_per_bim_unit": site.alpha,
        "n_bim_faces": len(bf),
        "n_correspondences": len(corr),
        "n_pairs": len(pairs),
        "wall_s": round(time.perf_counter() - t_start, 2),
        **plan.summary,
    }
