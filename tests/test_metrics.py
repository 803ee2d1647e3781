"""Metrics against ground truth: oracle at the floor, known perturbations give the expected errors."""

from __future__ import annotations

import json

import numpy as np
import pycolmap
import pytest
from helpers.geometry import look_at_camera

from bim_align.align import sim3
from bim_align.cameras import Camera
from bim_align.evaluate.metrics import MeshRaycaster, evaluate, evaluate_run, stage_metrics
from bim_align.io.correspondences import Correspondence, load_correspondences
from bim_align.run_folder import RunFolder

ALPHA = 0.1  # BIM in millimetres
# BIM (mm, y-up, far from the origin) -> world (m, z-up).
BIM_TO_WORLD = sim3.sim3_matrix(0.001, np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), [-300.0, 120.0, 0.0])


def wall_bim() -> tuple[np.ndarray, np.ndarray]:
    """One wall 40 m x 20 m in the world plane x = 0 (normal +x), expressed in BIM millimetres."""
    Vw = np.array([[0.0, -20, 0], [0, 20, 0], [0, 20, 20], [0, -20, 20]])
    return sim3.apply(sim3.invert_sim3(BIM_TO_WORLD), Vw), np.array([[0, 1, 2], [0, 2, 3]])


def gt_cameras() -> dict[str, Camera]:
    return {
        f"{i:04d}.jpg": look_at_camera(
            f"{i:04d}.jpg", [30.0, y, 8.0], [0.0, 0.6 * y, 9.0], f=400.0, width=320, height=240
        )
        for i, y in enumerate([-12.0, -6.0, 0.0, 6.0, 12.0])
    }


def correspondences(cams: dict[str, Camera], rng: np.random.Generator) -> list[Correspondence]:
    out = []
    for name, cam in cams.items():
        Xw = np.c_[np.zeros(6), rng.uniform(-12, 12, 6), rng.uniform(3, 17, 6)]
        uv, _ = cam.project(Xw)
        Xb = sim3.apply(sim3.invert_sim3(BIM_TO_WORLD), Xw)
        out += [Correspondence(image=name, pixel=p.tolist(), bim=x.tolist()) for p, x in zip(uv, Xb)]
    return out


def pinhole(K, M, X):
    """Independent projection: K [R|t] X, dehomogenised."""
    x = K @ (M[:3, :3] @ X + M[:3, 3])
    return x[:2] / x[2]


@pytest.fixture()
def scene():
    rng = np.random.default_rng(0)
    gt = gt_cameras()
    sfm_from_world = sim3.sim3_matrix(0.37, sim3.project_to_so3(rng.normal(size=(3, 3))), [4.0, -2.0, 1.0])
    sfm = {n: sim3.transform_camera(c, sfm_from_world) for n, c in gt.items()}
    V, F = wall_bim()
    return {
        "gt": gt,
        "sfm": sfm,
        "sfm_from_world": sfm_from_world,
        "V": V,
        "F": F,
        "corr": correspondences(gt, rng),
        "oracle": sfm_from_world @ BIM_TO_WORLD,
    }


def test_oracle_is_at_the_floor(scene):
    m = stage_metrics(
        scene["oracle"], scene["sfm"], scene["corr"], MeshRaycaster(scene["V"], scene["F"]), ALPHA
    )
    assert m.n_points == 30 and m.n_unregistered == 0 and m.n_ray_misses == 0
    assert m.rmse_px["mean"] < 1e-6 and m.rmse_px["p95"] < 1e-6
    assert m.rmse_cm["mean"] < 0.05  # float32 ray casting on a 40 m wall: well under a millimetre


def test_known_translation_gives_the_analytic_errors(scene):
    # Shift the aligned BIM by delta along the wall (world +y, 0.5 m) in the SfM frame.
    s_sfm = sim3.decompose_sim3(scene["sfm_from_world"])[0]
    delta_w = np.array([0.0, 0.5, 0.0])
    delta_sfm = sim3.apply_rotation(scene["sfm_from_world"], delta_w[None])[0] * s_sfm
    T = scene["oracle"].copy()
    T[:3, 3] += delta_sfm
    m = stage_metrics(T, scene["sfm"], scene["corr"], MeshRaycaster(scene["V"], scene["F"]), ALPHA)
    # 3D: the ray hits the shifted wall where the true point is, mapped back it lies delta away:
    # 0.5 m = 50 cm for every point, whatever the camera.
    for v in m.per_image_cm.values():
        assert v == pytest.approx(50.0, abs=0.05)
    # 2D: an independent projection of the shifted points in the SfM cameras.
    for name, cam in scene["sfm"].items():
        errs = []
        for c in scene["corr"]:
            if c.image == name:
                Xs = sim3.apply(scene["oracle"], np.asarray(c.bim)) + delta_sfm
                errs.append(np.linalg.norm(pinhole(cam.K, cam.cam_from_world, Xs) - np.asarray(c.pixel)))
        assert m.per_image_px[name] == pytest.approx(float(np.sqrt(np.mean(np.square(errs)))), rel=1e-9)
    vals = np.array(list(m.per_image_px.values()))
    assert m.rmse_px["mean"] == pytest.approx(vals.mean()) and m.rmse_px["median"] == pytest.approx(
        np.median(vals)
    )
    assert m.rmse_px["p95"] == pytest.approx(np.percentile(vals, 95))
    # Sanity on the magnitude: 0.5 m at about 30 m with f = 400 px is about 6-7 px.
    assert 4.0 < m.rmse_px["mean"] < 8.0


def test_scale_about_a_camera_is_invisible_to_it_but_not_to_another(scene):
    # Scale the aligned BIM by k about camera 0's centre: camera 0 sees no change in 2D or in 3D
    # (its ray hits c + k (X - c), which maps back to X); camera 4 sees the analytic error.
    k = 1.1
    c0w = scene["gt"]["0000.jpg"].center
    S_world = sim3.sim3_matrix(k, np.eye(3), (1 - k) * c0w)
    sw = scene["sfm_from_world"]
    T = sw @ S_world @ BIM_TO_WORLD
    m = stage_metrics(T, scene["sfm"], scene["corr"], MeshRaycaster(scene["V"], scene["F"]), ALPHA)
    assert m.per_image_px["0000.jpg"] < 1e-6 and m.per_image_cm["0000.jpg"] < 0.05
    c4w = scene["gt"]["0004.jpg"].center
    corr = [x for x in scene["corr"] if x.image == "0004.jpg"]
    err3, err2 = [], []
    for x in corr:
        Xw = sim3.apply(BIM_TO_WORLD, np.asarray(x.bim))
        # The scaled wall is the plane x = c0x (1 - k); intersect camera 4's ray through Xw with it.
        lam = (c4w[0] - c0w[0] * (1 - k)) / c4w[0]
        H = c4w + lam * (Xw - c4w)
        err3.append(np.linalg.norm(c0w + (H - c0w) / k - Xw) * 100.0)  # metres -> cm
        cam = scene["sfm"]["0004.jpg"]
        err2.append(
            np.linalg.norm(
                pinhole(cam.K, cam.cam_from_world, sim3.apply(T, np.asarray(x.bim))) - np.asarray(x.pixel)
            )
        )
    assert m.per_image_cm["0004.jpg"] == pytest.approx(float(np.sqrt(np.mean(np.square(err3)))), rel=1e-3)
    assert m.per_image_px["0004.jpg"] == pytest.approx(float(np.sqrt(np.mean(np.square(err2)))), rel=1e-9)
    assert m.per_image_cm["0004.jpg"] > 50.0  # a 10% scale error is metres at this range


def test_unregistered_images_and_ray_misses_are_counted(scene):
    corr = list(scene["corr"])
    corr.append(Correspondence(image="missing.jpg", pixel=[10.0, 10.0], bim=corr[0].bim))
    # Far above the image: this ray rises about 80 degrees and passes over the 20 m wall.
    corr.append(Correspondence(image="0000.jpg", pixel=[160.0, -2000.0], bim=corr[0].bim))
    m = stage_metrics(scene["oracle"], scene["sfm"], corr, MeshRaycaster(scene["V"], scene["F"]), ALPHA)
    assert m.n_unregistered == 1 and m.unregistered_images == ["missing.jpg"]
    assert m.n_ray_misses == 1 and m.n_points == 31


def _write_survey_files(tmp_path, scene, noise_m: float = 0.0):
    rng = np.random.default_rng(1)
    pairs = []
    for _ in range(20):
        Xw = np.array([0.0, rng.uniform(-15, 15), rng.uniform(1, 19)])
        Xb = sim3.apply(sim3.invert_sim3(BIM_TO_WORLD), Xw)
        pairs.append({"bim": Xb.tolist(), "asbuilt": (Xw + rng.normal(scale=noise_m, size=3)).tolist()})
    corr = {
        "alpha_cm_per_bim_unit": ALPHA,
        "pairs": pairs,
        "correspondences": [c.model_dump() for c in scene["corr"]],
    }
    (tmp_path / "correspondences.json").write_text(json.dumps(corr))
    (tmp_path / "cameras.json").write_text(
        json.dumps({"cameras": [c.to_json() for c in scene["gt"].values()]})
    )
    (tmp_path / "site.json").write_text(json.dumps({"bim_to_world": BIM_TO_WORLD.tolist(), "units": "mm"}))
    return tmp_path / "correspondences.json"


def test_manual_baseline_and_oracle_from_a_synthetic_folder(tmp_path, scene):
    path = _write_survey_files(tmp_path, scene, noise_m=0.0)
    corr = load_correspondences(path)
    res, frame = evaluate(scene["sfm"], corr, {}, scene["V"], scene["F"])
    assert frame.source.startswith("cameras:") and frame.n_cameras == 5
    np.testing.assert_allclose(frame.sfm_from_frame, scene["sfm_from_world"], atol=1e-8)
    assert set(res) == {"manual", "oracle"}
    for name in ("manual", "oracle"):
        assert res[name].rmse_px["mean"] < 1e-5 and res[name].rmse_cm["mean"] < 0.05


def test_evaluate_run_writes_metrics_json(tmp_path, scene):
    src = tmp_path / "survey"
    src.mkdir()
    path = _write_survey_files(src, scene, noise_m=0.02)
    run = RunFolder(tmp_path / "run")
    rec = pycolmap.Reconstruction()
    for i, c in enumerate(scene["sfm"].values(), start=1):
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(
                model="PINHOLE",
                width=c.width,
                height=c.height,
                camera_id=i,
                params=[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]],
            )
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(c.cam_from_world[:3, :3]), c.cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=c.name, camera_id=i, image_id=i), pose)
    run.sfm_dir.mkdir(parents=True)
    rec.write(str(run.sfm_dir))
    (run.root / "bim").mkdir()
    np.savez(run.root / "bim" / "mesh.npz", vertices=scene["V"], faces=scene["F"])
    init = scene["oracle"].copy()
    init[:3, 3] += 1.0
    run.alignment_json.write_text(
        json.dumps(
            {
                "bim_to_sfm": init.tolist(),
                "stages": {"init": init.tolist()},
                "units": {"bim": "mm", "alpha_cm_per_bim_unit": ALPHA},
            }
        )
    )
    art = evaluate_run(run.root, path)
    doc = json.loads(run.metrics_json.read_text())
    assert set(doc["stages"]) == {"init", "manual", "oracle"} == set(art.stages)
    assert doc["stages"]["oracle"]["rmse_px"]["mean"] < 1e-3
    # Manual pairs picked with 2 cm noise: a few cm and a fraction of a pixel from the truth.
    assert (
        doc["stages"]["manual"]["rmse_cm"]["mean"] < 5.0 and doc["stages"]["manual"]["rmse_px"]["mean"] < 1.0
    )
    assert doc["stages"]["init"]["rmse_px"]["mean"] > 10 * doc["stages"]["manual"]["rmse_px"]["mean"]
    assert np.allclose(
        doc["stages"]["manual"]["bim_to_sfm"], scene["oracle"], atol=0.05 * np.abs(scene["oracle"]).max()
    )


def test_oracle_with_noisy_sfm_cameras_sits_at_their_reprojection_floor(tmp_path, scene):
    # SfM poses with 0.1 deg / 3 cm errors: the oracle's 2D error is what those pose errors alone
    # cause, computed here independently by projecting the true points with the noisy cameras.
    rng = np.random.default_rng(5)
    sw = scene["sfm_from_world"]
    noisy = {}
    for n, c in scene["gt"].items():
        M = c.cam_from_world.copy()
        w = rng.normal(scale=np.radians(0.1), size=3)
        dR = sim3.project_to_so3(np.eye(3) + np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]))
        centre = c.center + rng.normal(scale=0.03, size=3)
        M[:3, :3] = dR @ M[:3, :3]
        M[:3, 3] = -M[:3, :3] @ centre
        noisy[n] = sim3.transform_camera(Camera(n, c.K, M, c.width, c.height), sw)
    path = _write_survey_files(tmp_path, scene)
    res, frame = evaluate(noisy, load_correspondences(path), {}, scene["V"], scene["F"])
    expected = {}
    for n, cam in noisy.items():
        e = [
            np.linalg.norm(
                pinhole(cam.K, cam.cam_from_world, sim3.apply(sw @ BIM_TO_WORLD, np.asarray(x.bim)))
                - np.asarray(x.pixel)
            )
            for x in scene["corr"]
            if x.image == n
        ]
        expected[n] = float(np.sqrt(np.mean(np.square(e))))
    got = res["oracle"].per_image_px
    assert np.mean(list(expected.values())) > 0.3  # the noise is visible
    # The fitted frame is the least-squares one, so the floor it reaches is at or below the true frame's.
    assert np.mean(list(got.values())) <= 1.05 * np.mean(list(expected.values()))
    assert np.mean(list(got.values())) >= 0.5 * np.mean(list(expected.values()))
    assert sim3.sim3_difference(frame.sfm_from_frame, sw)["rotation_deg"] < 0.1
