"""GPS to local ENU and the robust SfM -> ENU registration (bim_align.reconstruct.georef), GPS per photo."""

from __future__ import annotations

import numpy as np
import pytest

from bim_align.artifacts import GpsFix, ImageRecord, SurveyArtifact
from bim_align.geometry import transform_points
from bim_align.io.exif import ExifInfo, GpsPosition
from bim_align.reconstruct.georef import (
    ecef_to_geodetic,
    enu_to_geodetic,
    geodetic_to_ecef,
    geodetic_to_enu,
    georeference,
    robust_similarity,
)
from bim_align.reconstruct.sfm import gps_positions

ORIGIN = (47.376887, 8.541694, 432.0)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    import cv2

    a = np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg)
    return cv2.Rodrigues(a)[0]


def test_wgs84_ecef_enu_agree_with_colmap_and_invert():
    import pycolmap

    lla = np.array([ORIGIN, [47.3801, 8.5502, 500.0], [-33.87, 151.21, -10.0], [0.0, 179.9, 8000.0]])
    ecef = geodetic_to_ecef(lla[:, 0], lla[:, 1], lla[:, 2])
    assert np.abs(ecef - np.array(pycolmap.GPSTransform().ellipsoid_to_ecef(lla))).max() < 1e-3
    assert np.abs(ecef_to_geodetic(ecef) - lla).max() < 1e-6
    enu = geodetic_to_enu(lla[:2], ORIGIN)
    ref = np.array(pycolmap.GPSTransform().ellipsoid_to_enu(lla[:2], *ORIGIN))
    assert np.abs(enu - ref).max() < 1e-3
    assert np.allclose(enu[0], 0) and enu[1, 0] > 600 and enu[1, 1] > 300  # east, north of the origin
    assert np.abs(enu_to_geodetic(enu, ORIGIN) - lla[:2]).max() < 1e-7


def _survey(rng: np.random.Generator, n: int = 30):
    """Cameras on two flight lines at 30-40 m height; their SfM frame is a random similarity of ENU."""
    t = np.linspace(0, 60, n // 2)
    enu = np.concatenate(
        [
            np.stack([t, np.zeros_like(t), np.full_like(t, 30.0)], 1),
            np.stack([t, np.full_like(t, 25.0), np.full_like(t, 40.0)], 1),
        ]
    )
    enu = enu + [12.0, -7.0, 0.0]
    R = _rot([0.3, -0.5, 0.8], 73.0)
    s, tr = 0.0371, np.array([0.4, -1.2, 3.3])
    sfm = (enu - tr) @ R / s  # enu = s R sfm + tr
    return enu, sfm, s


def test_georeference_recovers_metric_enu_and_rejects_bad_fixes():
    rng = np.random.default_rng(3)
    enu, sfm, s = _survey(rng)
    noisy = enu + rng.normal(0, 0.3, enu.shape)
    bad = [4, 11, 20]
    noisy[bad] += [[40.0, 0, 0], [0, -35.0, 5.0], [0, 0, 60.0]]  # multipath, a stale fix, a wrong altitude
    names = [f"{i:03d}.jpg" for i in range(len(enu))]
    gps = dict(zip(names, (tuple(x) for x in enu_to_geodetic(noisy, ORIGIN))))
    geo, why = georeference(dict(zip(names, sfm)), gps, inlier_m=2.0)
    assert geo is not None, why
    assert geo.scale == pytest.approx(s, rel=0.01)  # metres per SfM unit
    assert sorted(set(names) - set(geo.inliers)) == [names[i] for i in bad]
    assert geo.n_gps == len(names) and geo.n_used == len(names) - 3
    # ENU at the first fix used: the registered centres land on the truth (minus that origin's offset).
    o = geodetic_to_enu(np.array([gps[geo.inliers[0]]]), ORIGIN)[0]
    reg = transform_points(geo.sfm_to_enu, sfm)
    assert np.abs(reg - (enu - o)).max() < 0.5
    assert max(geo.residuals_m[n] for n in geo.inliers) < 1.5
    assert min(geo.residuals_m[names[i]] for i in bad) > 30
    rec = geo.to_json()
    assert rec["origin"]["latitude"] == pytest.approx(gps[geo.inliers[0]][0])
    assert rec["outliers"] == [names[i] for i in bad] and 0.1 < rec["rmse_m"] < 0.8


def test_no_registration_from_one_straight_line_or_too_few_fixes():
    t = np.linspace(0, 80, 12)
    enu = np.stack([t, 0.5 * t, np.full_like(t, 30.0)], 1)
    names = [f"{i}.jpg" for i in range(12)]
    gps = dict(zip(names, (tuple(x) for x in enu_to_geodetic(enu, ORIGIN))))
    geo, why = georeference(dict(zip(names, enu * 0.1)), gps, inlier_m=3.0)
    assert geo is None and "one line" in why
    geo, why = georeference({n: enu[i] for i, n in enumerate(names[:2])}, gps, inlier_m=3.0)
    assert geo is None and "2 registered camera(s) with GPS" in why


def test_robust_similarity_is_exact_without_noise():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3)) * 10
    T = np.eye(4)
    T[:3, :3] = 2.5 * _rot([1, 2, 3], 40)
    T[:3, 3] = [5, -6, 7]
    fit = robust_similarity(src, transform_points(T, src), inlier_m=0.01)
    assert fit is not None and fit.inliers.all() and np.allclose(fit.T, T, atol=1e-9)


def _record(name: str, t: float | None) -> ImageRecord:
    return ImageRecord(name=name, sha256="0" * 64, width=4, height=3, bytes=1, timestamp=t)


def test_gps_per_photo_from_exif_first_else_mcap_fixes_interpolated():
    fixes = [
        GpsFix(t=100.0, latitude=47.0, longitude=8.0, altitude=400.0),
        GpsFix(t=101.0, latitude=47.0001, longitude=8.0002, altitude=402.0),
        GpsFix(t=102.0, latitude=47.0002, longitude=8.0004, altitude=404.0),
    ]
    survey = SurveyArtifact(
        run_dir="/tmp",
        image_dir="/tmp",
        source="mcap",
        images=[
            _record("a.jpg", 100.5),
            _record("b.jpg", 102.0),
            _record("c.jpg", 110.0),
            _record("d.jpg", None),
        ],
        gps=fixes,
    )
    gps, src = gps_positions(survey, {})
    assert src == "mcap" and sorted(gps) == ["a.jpg", "b.jpg"]  # c: 8 s past the last fix; d: no time
    assert gps["a.jpg"] == pytest.approx((47.00005, 8.0001, 401.0))
    assert gps["b.jpg"] == pytest.approx((47.0002, 8.0004, 404.0))
    exif = {"a.jpg": ExifInfo(4, 3, gps=GpsPosition(1.0, 2.0, 3.0))}
    gps, src = gps_positions(survey, exif)
    assert src == "exif" and gps == {"a.jpg": (1.0, 2.0, 3.0)}
