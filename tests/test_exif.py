"""EXIF reading (bim_align.io.exif): camera, focal length, GPS; agreement with COLMAP's own reader."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from bim_align.io.exif import ExifInfo, GpsPosition, exif_bytes, focal_px_from_35mm, insert_exif, read_exif


def _jpeg(w: int = 400, h: int = 300, seed: int = 0) -> bytes:
    img = (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def test_gps_camera_and_focal_round_trip_without_reencoding(tmp_path: Path):
    raw = _jpeg()
    gps = GpsPosition(-33.868812, 151.209291, -12.5)  # south, east, below sea level
    data = insert_exif(raw, exif_bytes(make="DJI", model="FC6310", focal_35mm=24, gps=gps))
    (tmp_path / "a.jpg").write_bytes(data)
    e = read_exif(tmp_path / "a.jpg")
    assert (e.width, e.height, e.make, e.model, e.camera) == (400, 300, "DJI", "FC6310", "DJI FC6310")
    assert e.focal_px == pytest.approx(24 * 500 / math.hypot(36, 24))
    assert e.gps is not None
    # EXIF stores seconds as rationals: a few millimetres of rounding at most.
    assert abs(e.gps.latitude - gps.latitude) < 1e-7 and abs(e.gps.longitude - gps.longitude) < 1e-7
    assert e.gps.altitude == pytest.approx(-12.5)
    same = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(same, cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR))


def test_insert_exif_replaces_an_old_block(tmp_path: Path):
    first = insert_exif(_jpeg(), exif_bytes(make="Old", gps=GpsPosition(10.0, 20.0, 5.0)))
    second = insert_exif(first, exif_bytes(make="New"))
    (tmp_path / "b.jpg").write_bytes(second)
    e = read_exif(tmp_path / "b.jpg")
    assert e.make == "New" and e.gps is None
    assert second.count(b"Exif\x00\x00") == 1
    with pytest.raises(ValueError, match="not a JPEG"):
        insert_exif(b"\x89PNG....", exif_bytes(make="x"))


def test_colmap_reads_the_same_gps_and_focal(tmp_path: Path):
    import pycolmap

    gps = GpsPosition(47.376887, 8.541694, 432.25)
    p = tmp_path / "c.jpg"
    p.write_bytes(insert_exif(_jpeg(640, 480), exif_bytes(make="Acme", model="Q1", focal_35mm=28, gps=gps)))
    b = pycolmap.Bitmap.read(str(p), False)
    e = read_exif(p)
    assert b.exif_latitude() == pytest.approx(e.gps.latitude, abs=1e-7)
    assert b.exif_longitude() == pytest.approx(e.gps.longitude, abs=1e-7)
    assert b.exif_altitude() == pytest.approx(e.gps.altitude, abs=1e-3)
    assert b.exif_focal_length() == pytest.approx(e.focal_px, rel=1e-3)  # COLMAP's rule, not a cruder one


def test_photos_without_exif_or_not_images(tmp_path: Path):
    cv2.imwrite(str(tmp_path / "plain.png"), np.zeros((30, 40, 3), np.uint8))
    e = read_exif(tmp_path / "plain.png")
    assert e == ExifInfo(40, 30)
    assert e.camera is None and e.focal_px is None and e.gps is None
    (tmp_path / "junk.jpg").write_bytes(b"not an image at all")
    assert read_exif(tmp_path / "junk.jpg") == ExifInfo(0, 0)
    assert read_exif(tmp_path / "missing.jpg") == ExifInfo(0, 0)


def test_focal_from_35mm_uses_the_diagonal():
    # A 4:3 sensor: the 35 mm equivalence is by diagonal, not by width (36 mm over 4000 px would say 2667).
    assert focal_px_from_35mm(24, 4000, 3000) == pytest.approx(24 * 5000 / math.hypot(36, 24))
    assert focal_px_from_35mm(24, 3000, 4000) == pytest.approx(focal_px_from_35mm(24, 4000, 3000))
