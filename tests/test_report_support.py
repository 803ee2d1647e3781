"""Builders of small run folders with known ground truth, for the overlay and report tests.

No test functions here: ``make_box_run`` ray casts a two-block building (in mm, Z-up) seen by a ring
of cameras in an "SfM" frame related to the BIM by a known similarity, and writes a run folder as
the pipeline would (survey.json, sfm/ as a COLMAP model, bim/bim.ply, alignment.json with
perturbed init/coarse and exact fine, run.json stage times). Independent of SfM and of the renderer.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from bim_align.cameras import Camera
from bim_align.geometry import look_at
from bim_align.priors.synthetic_inputs import bim_artifact_for_mesh


def rot(axis, deg: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return trimesh.transformations.rotation_matrix(np.deg2rad(deg), axis)[:3, :3]


def sim3(s: float, R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = t
    return T


def box_building_mm() -> trimesh.Trimesh:
    """A 20 x 12 x 9 m block and an 8 x 8 x 5 m wing, in mm, Z-up, ground at z = 0."""
    a = trimesh.creation.box(
        [20000, 12000, 9000], transform=trimesh.transformations.translation_matrix([0, 0, 4500])
    )
    b = trimesh.creation.box(
        [8000, 8000, 5000], transform=trimesh.transformations.translation_matrix([14000, 2000, 2500])
    )
    return trimesh.util.concatenate([a, b])


GT_BIM_TO_SFM = sim3(0.5e-3, rot([0.3, -0.2, 1.0], 37.0), [3.0, -2.0, 1.5])
"""The 'unknown' similarity of the fixture: BIM mm -> SfM units (0.5 SfM units per metre)."""


def ring_cameras(n: int = 8, width: int = 320, height: int = 240) -> list[Camera]:
    """Cameras on an elevated ring around the building, expressed in the SfM frame."""
    T = GT_BIM_TO_SFM
    target_bim = np.array([3000.0, 0.0, 4000.0])
    K = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1.0]])
    cams = []
    for i in range(n):
        ang = np.deg2rad(20 + 360.0 * i / n)
        c_bim = target_bim + np.array([42000 * np.cos(ang), 42000 * np.sin(ang), 16000.0])
        # look_at in the BIM frame (Z-up), then re-express the pose in the SfM frame.
        cfw_bim = look_at(c_bim, target_bim)
        s = np.cbrt(np.linalg.det(T[:3, :3]))
        R_sfm = T[:3, :3] / s
        c_sfm = T[:3, :3] @ c_bim + T[:3, 3]
        R = cfw_bim[:3, :3] @ R_sfm.T
        cfw = np.eye(4)
        cfw[:3, :3] = R
        cfw[:3, 3] = -R @ c_sfm
        cams.append(
            Camera(
                f"{i:04d}.png", K.copy(), cfw, width, height, "PINHOLE", [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]
            )
        )
    return cams


def render_photo(mesh_sfm: trimesh.Trimesh, ground_sfm: trimesh.Trimesh, cam: Camera, seed: int = 0):
    """Shaded photo (BGR uint8) and building mask of the mesh + ground, by ray casting."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    bid = scene.add_triangles(mesh_sfm.vertices.astype(np.float32), mesh_sfm.faces.astype(np.uint32))
    scene.add_triangles(ground_sfm.vertices.astype(np.float32), ground_sfm.faces.astype(np.uint32))
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
    hit = scene.cast_rays(np.concatenate([o, d], 1).astype(np.float32))
    gid = hit["geometry_ids"].numpy()
    n = hit["primitive_normals"].numpy()
    light = np.array([0.4, 0.3, 0.85])
    light = light / np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.abs(n @ light)
    rng = np.random.default_rng(seed)
    img = np.empty((len(gid), 3))
    img[:] = (235, 200, 160)  # sky
    is_b = gid == bid
    is_g = (gid != bid) & (gid != o3d.t.geometry.RaycastingScene.INVALID_ID)
    img[is_b] = np.array([170, 180, 200])[None] * shade[is_b, None]
    img[is_g] = np.array([80, 130, 110])[None] * shade[is_g, None]
    img += rng.normal(0, 4, img.shape)
    photo = np.clip(img, 0, 255).astype(np.uint8).reshape(cam.height, cam.width, 3)
    return photo, is_b.reshape(cam.height, cam.width)


def write_colmap(cams: list[Camera], sfm_dir: Path, points: np.ndarray | None = None) -> None:
    import pycolmap

    sfm_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    for i, c in enumerate(cams, start=1):
        pc = pycolmap.Camera(
            model="PINHOLE",
            width=c.width,
            height=c.height,
            params=[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]],
            camera_id=i,
        )
        rec.add_camera_with_trivial_rig(pc)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(c.cam_from_world[:3, :3]), c.cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=c.name, camera_id=i, image_id=i), pose)
    if points is not None:
        for p in points:
            rec.add_point3D(np.asarray(p, float), pycolmap.Track(), np.array([128, 128, 128], np.uint8))
    rec.write(str(sfm_dir))


PERTURB = {
    # stage -> (extra rotation deg, translation as a fraction of the building size, scale factor)
    "init": (12.0, 0.15, 1.15),
    "coarse": (2.0, 0.02, 1.02),
    "fine": (0.0, 0.0, 1.0),
}


def perturbed(
    T: np.ndarray, deg: float, frac: float, sfac: float, centre: np.ndarray, size: float
) -> np.ndarray:
    """``T`` followed by a similarity about the building centre (in the SfM frame)."""
    D = np.eye(4)
    D[:3, :3] = sfac * rot([0.2, 0.9, 0.4], deg)
    D[:3, 3] = centre - D[:3, :3] @ centre + frac * size * np.array([0.6, -0.8, 0.0])
    return D @ T


def make_box_run(
    root: Path,
    n_views: int = 8,
    width: int = 320,
    height: int = 240,
    stages: tuple[str, ...] = ("init", "coarse", "fine"),
) -> dict:
    """Write a run folder under ``root/run`` (photos under ``root/images``); returns what the tests need."""
    from bim_align.io.images import scan_survey, write_survey
    from bim_align.run_folder import RunFolder

    root = Path(root)
    run = RunFolder(root / "run")
    bim = box_building_mm()
    bim_artifact_for_mesh(run, bim.vertices, bim.faces, "mm", 0.1)  # run/bim/ as the load-bim stage writes it
    T = GT_BIM_TO_SFM
    mesh_sfm = bim.copy()
    mesh_sfm.apply_transform(T)
    ground = trimesh.creation.box(
        [400000, 400000, 10], transform=trimesh.transformations.translation_matrix([0, 0, -5])
    )
    ground.apply_transform(T)
    cams = ring_cameras(n_views, width, height)
    img_dir = root / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    masks = {}
    for i, c in enumerate(cams):
        photo, mask = render_photo(mesh_sfm, ground, c, seed=i)
        cv2.imwrite(str(img_dir / c.name), photo)
        masks[c.name] = mask
    write_survey(scan_survey(img_dir, run.root), run.survey_json)
    pts = trimesh.sample.sample_surface(mesh_sfm, 500, seed=0)[0]
    write_colmap(cams, run.sfm_dir, pts)
    centre = mesh_sfm.bounds.mean(axis=0)
    size = float(np.linalg.norm(mesh_sfm.extents))
    mats = {s: perturbed(T, *PERTURB[s], centre, size) for s in stages}
    final = mats[list(stages)[-1]] if stages else T
    align = {
        "bim_to_sfm": final.tolist(),
        "stages": {k: v.tolist() for k, v in mats.items()},
        "scale": float(np.cbrt(np.linalg.det(final[:3, :3]))),
        "units": {"bim": "mm", "alpha_cm_per_bim_unit": 0.1},
        "init_candidates": [
            {"rotation_index": i, "score": float(0.2 + 0.8 * ((i * 7) % 24) / 23)} for i in range(24)
        ],
        "history": {
            s: {
                "step": list(range(0, 50, 5)),
                "loss": [float(1.0 / (1 + k)) for k in range(10)],
                "log_scale": [float(-0.1 * np.exp(-k / 3)) for k in range(10)],
                "rot_deg": [float(5 * np.exp(-k / 3)) for k in range(10)],
                "trans": [float(0.3 * np.exp(-k / 3)) for k in range(10)],
            }
            for s in stages
            if s in ("coarse", "fine")
        },
    }
    run.alignment_json.write_text(json.dumps(align))
    log = run.read_log()
    log.update(
        {
            "seed": 0,
            "device": "cpu",
            "config": {"preset": "quick"},
            "stages": {
                "survey": {"status": "ok", "wall_s": 0.1},
                "sfm": {"status": "ok", "wall_s": 12.5},
                **{s: {"status": "ok", "wall_s": 3.0 + i} for i, s in enumerate(stages)},
            },
        }
    )
    run.write_log(log)
    return {"run": run, "cams": cams, "masks": masks, "T": T, "stage_T": mats, "bim": bim}


def drawn_mask(overlay_bgr: np.ndarray, photo_bgr: np.ndarray, thresh: int = 60) -> np.ndarray:
    """Pixels the overlay changed (lines), found by differencing against the photo."""
    diff = np.abs(overlay_bgr.astype(int) - photo_bgr.astype(int)).sum(axis=2)
    return diff > thresh


def boundary(mask: np.ndarray) -> np.ndarray:
    """Inner boundary pixels of a binary mask (pixels of the mask with a 4-neighbour outside it)."""
    m = mask.astype(np.uint8)
    er = cv2.erode(m, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return (m > 0) & (er == 0)


def recall_within(target: np.ndarray, drawn: np.ndarray, radius_px: float) -> float:
    """Fraction of ``target`` pixels within ``radius_px`` of a ``drawn`` pixel."""
    if not target.any():
        return float("nan")
    dist = cv2.distanceTransform((~drawn).astype(np.uint8), cv2.DIST_L2, 5)
    return float((dist[target] <= radius_px).mean())


def fixture_metrics(d: dict, alpha_cm: float = 0.1) -> dict:
    """metrics.json of a box run, computed from its ground truth (the same contract evaluate_run writes).

    Annotations are the BIM's corner points seen by each camera; the 2D error is the distance between
    the projections under a stage's transform and under the ground truth, the 3D error the BIM-frame
    distance between the annotated point and its position pulled back through the stage's transform.
    """
    bim = d["bim"]
    q = np.unique(np.round(bim.vertices, 6), axis=0)
    T_gt = d["T"]
    out = {}
    for stage, T in {**d["stage_T"], "oracle": T_gt}.items():
        Tinv = np.linalg.inv(T)
        per_px, per_cm = {}, {}
        for c in d["cams"]:
            gt_uv, z = c.project(q @ T_gt[:3, :3].T + T_gt[:3, 3])
            uv, _ = c.project(q @ T[:3, :3].T + T[:3, 3])
            ok = z > 0
            per_px[c.name] = float(np.sqrt(np.mean(np.sum((uv[ok] - gt_uv[ok]) ** 2, axis=1))))
            x_sfm = q[ok] @ T_gt[:3, :3].T + T_gt[:3, 3]
            back = x_sfm @ Tinv[:3, :3].T + Tinv[:3, 3]
            per_cm[c.name] = float(alpha_cm * np.sqrt(np.mean(np.sum((back - q[ok]) ** 2, axis=1))))
        px, cm = np.array(list(per_px.values())), np.array(list(per_cm.values()))
        out[stage] = {
            "rmse_px": {
                "mean": float(px.mean()),
                "median": float(np.median(px)),
                "p95": float(np.percentile(px, 95)),
            },
            "rmse_cm": {
                "mean": float(cm.mean()),
                "median": float(np.median(cm)),
                "p95": float(np.percentile(cm, 95)),
            },
            "per_image_px": per_px,
            "per_image_cm": per_cm,
            "n_points": int(len(q) * len(d["cams"])),
            "bim_to_sfm": T.tolist(),
        }
    return {"run_dir": str(d["run"].root), "stages": out}


SFM_FROM_WORLD = sim3(0.37, rot([0.5, 0.1, -0.3], 71.0), [-4.0, 9.0, 2.0])
"""The fixture's 'SfM' frame: an arbitrary similarity away from the synthetic world, as COLMAP's is."""


def small_synthetic_survey(out: Path, seed: int = 0, n_images: int = 6):
    """A few-image synthetic survey (supersampling and atlases reduced: a test fixture, seconds)."""
    from bim_align.synthetic.config import SynthConfig
    from bim_align.synthetic.generate import generate_survey
    from bim_align.synthetic.survey import load_survey

    cfg = SynthConfig(n_images=n_images, supersample=1, atlas_size=512, orbit_fraction=1.0)
    generate_survey(out, seed, cfg, "quick")
    return load_survey(out)


def make_synthetic_run(survey, root: Path, stages: tuple[str, ...] = ("init", "coarse", "fine")) -> dict:
    """A run folder over a synthetic survey: GT cameras in an 'SfM' frame, stages from the GT transform."""
    from bim_align.align.sim3 import transform_camera
    from bim_align.io.images import scan_survey, write_survey
    from bim_align.run_folder import RunFolder

    run = RunFolder(Path(root))
    bim = trimesh.load(survey.bim_path, force="mesh", process=False)
    bim_artifact_for_mesh(run, bim.vertices, bim.faces, survey.units, survey.alpha)
    write_survey(scan_survey(survey.images_dir, run.root), run.survey_json)
    cams = [transform_camera(c, SFM_FROM_WORLD) for c in survey.cameras.values()]
    write_colmap(cams, run.sfm_dir)
    T = SFM_FROM_WORLD @ survey.bim_to_world
    verts = bim.vertices @ T[:3, :3].T + T[:3, 3]
    centre = verts.mean(axis=0)
    size = float(np.linalg.norm(verts.max(0) - verts.min(0)))
    mats = {s: perturbed(T, *PERTURB[s], centre, size) for s in stages}
    run.alignment_json.write_text(
        json.dumps(
            {
                "bim_to_sfm": mats[stages[-1]].tolist(),
                "stages": {k: v.tolist() for k, v in mats.items()},
                "units": {"bim": survey.units, "alpha_cm_per_bim_unit": survey.alpha},
            }
        )
    )
    return {"run": run, "T": T, "stage_T": mats, "cams": {c.name: c for c in cams}}
