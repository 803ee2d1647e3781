"""Slow: SfM on a synthetic survey with GPS in EXIF comes out metric and gravity-aligned, and says so;
photos of a second camera (another size) are registered, not dropped."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from bim_align.config import preset
from bim_align.geometry import umeyama
from bim_align.io.colmap import read_sparse_model
from bim_align.io.exif import GpsPosition, exif_bytes, insert_exif
from bim_align.io.images import scan_survey
from bim_align.reconstruct.georef import enu_to_geodetic
from bim_align.reconstruct.sfm import GEOREF_FILE, run_sfm
from bim_align.run_folder import RunFolder

pytestmark = pytest.mark.slow

ORIGIN = (46.5191, 6.5668, 380.0)
YAW_DEG = 35.0  # the synthetic world's x axis points 35 degrees north of east
GPS_NOISE_M = 0.3


def _enu_from_world() -> tuple[np.ndarray, np.ndarray]:
    a = np.radians(YAW_DEG)
    Q = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return Q, np.array([120.0, -80.0, 15.0])


@pytest.fixture(scope="module")
def gps_survey(tmp_path_factory: pytest.TempPathFactory):
    """The quick synthetic survey (seed 0, 24 photos at 320x240) with noisy GPS and a camera name in EXIF."""
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.generate import generate_survey

    root = tmp_path_factory.mktemp("gps")
    generate_survey(root / "survey", 0, preset("quick").synth, "quick")
    survey = load_survey(root / "survey")
    Q, o = _enu_from_world()
    rng = np.random.default_rng(0)
    truth = {}
    for name, cam in survey.cameras.items():
        enu = Q @ cam.center + o
        truth[name] = enu
        lat, lon, alt = enu_to_geodetic(enu + rng.normal(0, GPS_NOISE_M, 3), ORIGIN)[0]
        p = survey.images_dir / name
        p.write_bytes(
            insert_exif(
                p.read_bytes(), exif_bytes(make="Synth", model="Cam320", gps=GpsPosition(lat, lon, alt))
            )
        )
    return survey, truth


def test_gps_in_exif_makes_the_sfm_frame_metric_and_recorded(gps_survey, tmp_path: Path):
    survey, truth = gps_survey
    run = RunFolder(tmp_path / "run")
    cfg = preset("quick").sfm.model_copy(update={"gps_accuracy_m": 1.5})
    recon = run_sfm(scan_survey(survey.images_dir, run.root), cfg, run)
    assert recon.registered == recon.total == 24
    geo = recon.summary["georef"]
    assert geo["registered"] and geo["source"] == "exif" and geo["n_used"] >= 22, geo
    assert recon.summary["gps"]["images"] == 24
    rec = json.loads((run.sfm_dir / GEOREF_FILE).read_text())
    assert recon.files["georef"].path.endswith(GEOREF_FILE)
    assert set(rec["residual_m"]) == set(truth) and rec["origin"]["latitude"] == pytest.approx(
        ORIGIN[0], abs=1e-3
    )
    assert max(rec["residual_m"][n] for n in rec["residual_m"] if n not in rec["outliers"]) < 1.5

    model = read_sparse_model(run.sfm_dir)
    names = sorted(truth)
    got = np.array([model.cameras[n].center for n in names])
    want = np.array([truth[n] for n in names])
    T = umeyama(got, want)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    R = T[:3, :3] / s
    tilt = np.degrees(np.arccos(np.clip(R[2, 2], -1, 1)))
    yaw = np.degrees(np.arctan2(R[1, 0], R[0, 0]))
    print(f"georef: scale {s:.4f} of the truth, up tilt {tilt:.2f} deg, yaw {yaw:.2f} deg, {geo}")
    assert abs(s - 1.0) < 0.02  # metric within 2 %
    assert tilt < 1.0 and abs(yaw) < 1.0  # z is up and x east, not just some frame
    # The model itself moved: its own distances are metres.
    d_got = np.linalg.norm(got[:, None] - got[None], axis=-1)[np.triu_indices(len(names), 1)]
    d_want = np.linalg.norm(want[:, None] - want[None], axis=-1)[np.triu_indices(len(names), 1)]
    assert np.median(d_got / d_want) == pytest.approx(1.0, abs=0.02)


def test_a_second_camera_of_another_size_is_registered(gps_survey, tmp_path: Path):
    survey, _ = gps_survey
    img = tmp_path / "images"
    shutil.copytree(survey.images_dir, img)
    small = sorted(survey.cameras)[::4]  # 6 of 24 photos from a 240x180 camera
    for n in small:
        data = cv2.imread(str(img / n))
        cv2.imwrite(str(img / n), cv2.resize(data, (240, 180), interpolation=cv2.INTER_AREA))
    run = RunFolder(tmp_path / "run")
    cfg = preset("quick").sfm.model_copy(update={"georeference": False})
    recon = run_sfm(scan_survey(img, run.root), cfg, run)
    assert recon.registered == recon.total == 24, recon.unregistered
    cams = recon.summary["cameras"]
    assert sorted(c["images"] for c in cams) == [6, 18] and recon.summary["georef"] is None
    model = read_sparse_model(run.sfm_dir)
    assert {(model.cameras[n].width, model.cameras[n].height) for n in small} == {(240, 180)}


def test_gps_fixes_of_an_mcap_log_make_the_frame_metric(gps_survey, tmp_path: Path):
    """The same photos in a Foxglove MCAP log (1 Hz, no GPS in EXIF) with LocationFix at 2 Hz."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from mcap_protobuf.writer import Writer

    from bim_align.io.mcap import ingest_mcap

    survey, truth = gps_survey
    names = sorted(truth)
    rng = np.random.default_rng(1)
    t0 = 1_700_000_000
    log = tmp_path / "flight.mcap"
    with open(log, "wb") as f:
        w = Writer(f)
        for i, n in enumerate(names):
            data = insert_exif((survey.images_dir / n).read_bytes(), exif_bytes(make="Synth"))  # GPS stripped
            img = CompressedImage(format="jpeg", data=data, frame_id="cam")
            img.timestamp.seconds = t0 + i
            w.write_message("/cam", img, log_time=(t0 + i) * 10**9)
            nxt = truth[names[min(i + 1, len(names) - 1)]]
            for half, enu in ((0, truth[n]), (1, 0.5 * (truth[n] + nxt))):
                lat, lon, alt = enu_to_geodetic(enu + rng.normal(0, GPS_NOISE_M, 3), ORIGIN)[0]
                fix = LocationFix(latitude=lat, longitude=lon, altitude=alt, frame_id="gps")
                fix.timestamp.seconds, fix.timestamp.nanos = t0 + i, 500_000_000 * half
                w.write_message("/gps", fix, log_time=(t0 + i) * 10**9 + half * 500_000_000)
        w.finish()
    run = RunFolder(tmp_path / "run")
    art = ingest_mcap(log, run.root / "images", run.root)
    cfg = preset("quick").sfm.model_copy(update={"gps_accuracy_m": 1.5})
    recon = run_sfm(art, cfg, run)
    geo = recon.summary["georef"]
    assert recon.registered == 24 and geo["registered"] and geo["source"] == "mcap", geo
    assert recon.summary["gps"] == {"source": "mcap", "images": 24, "priors_written": 24}
    model = read_sparse_model(run.sfm_dir)
    got = np.array([model.cameras[f"{i:05d}.jpg"].center for i in range(len(names))])
    want = np.array([truth[n] for n in names])
    T = umeyama(got, want)
    s = float(np.cbrt(np.linalg.det(T[:3, :3])))
    print(
        f"mcap georef: scale {s:.4f}, tilt {np.degrees(np.arccos(np.clip(T[2, 2] / s, -1, 1))):.2f} deg, {geo}"
    )
    assert abs(s - 1.0) < 0.02 and T[2, 2] / s > np.cos(np.radians(1.0))


def test_sequential_matching_with_retrieval_registers_the_orbit(gps_survey, tmp_path: Path):
    """The large-survey path on the small orbit: 2 successors (+2^k) and 3 retrieved photos per photo."""
    survey, _ = gps_survey
    run = RunFolder(tmp_path / "run")
    cfg = preset("quick").sfm.model_copy(
        update={
            "matcher": "sequential",
            "sequential_overlap": 2,
            "retrieval_neighbors": 3,
            "georeference": False,
        }
    )
    recon = run_sfm(scan_survey(survey.images_dir, run.root), cfg, run)
    assert recon.summary["matcher"] == "sequential"
    assert recon.summary["pairs"] < 24 * 23 // 2 // 2  # under half of the exhaustive pairs
    assert recon.registered == recon.total == 24, recon.unregistered
    assert recon.mean_reprojection_error_px < 1.0
