"""MCAP ingestion: write logs with images and GPS (Foxglove protobuf and ROS 2), ingest, check counts and fixes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from bim_align.errors import InputError
from bim_align.hashing import sha256_bytes
from bim_align.io.mcap import McapConfig, ingest_mcap, read_gps

LAT0, LON0, ALT0 = 47.3769, 8.5417, 420.0
SPEED_M_S = 2.0  # the drone flies east at 2 m/s
N_FRAMES = 10  # one frame per second
M_PER_DEG_LAT = 6_371_008.8 * np.pi / 180.0

HEADER = """builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec"""
COMPRESSED_IMAGE = (
    "std_msgs/Header header\nstring format\nuint8[] data\n"
    "================================================================================\nMSG: std_msgs/Header\n"
    + HEADER
)
NAVSATFIX = (
    """std_msgs/Header header
sensor_msgs/NavSatStatus status
float64 latitude
float64 longitude
float64 altitude
float64[9] position_covariance
uint8 position_covariance_type
================================================================================
MSG: sensor_msgs/NavSatStatus
int8 status
uint16 service
================================================================================
MSG: std_msgs/Header
"""
    + HEADER
)


def _jpeg(i: int) -> bytes:
    rng = np.random.default_rng(i)
    img = cv2.resize(
        rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (64, 48), interpolation=cv2.INTER_NEAREST
    )
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def _fix(i: float) -> tuple[float, float, float]:
    east = SPEED_M_S * i
    lon = LON0 + east / (M_PER_DEG_LAT * np.cos(np.radians(LAT0)))
    return LAT0, lon, ALT0


def _write_foxglove(path: Path) -> list[bytes]:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
    from mcap_protobuf.writer import Writer

    t0 = 1_700_000_000
    frames = [_jpeg(i) for i in range(N_FRAMES)]
    with open(path, "wb") as f:
        w = Writer(f)
        for i in range(N_FRAMES):
            img = CompressedImage(format="jpeg", data=frames[i], frame_id="cam")
            img.timestamp.seconds = t0 + i
            w.write_message("/camera/image/compressed", img, log_time=(t0 + i) * 10**9 + 5)
            # GPS at 2 Hz, half a second apart
            for half in (0, 1):
                lat, lon, alt = _fix(i + 0.5 * half)
                fix = LocationFix(latitude=lat, longitude=lon, altitude=alt, frame_id="gps")
                fix.timestamp.seconds = t0 + i
                fix.timestamp.nanos = 500_000_000 * half
                w.write_message("/gps", fix, log_time=(t0 + i) * 10**9 + half * 500_000_000)
        w.finish()
    return frames


def _write_ros2(path: Path) -> list[bytes]:
    from mcap_ros2.writer import Writer

    t0 = 1_700_000_000
    frames = [_jpeg(100 + i) for i in range(N_FRAMES)]
    with open(path, "wb") as f:
        w = Writer(f)
        img_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE)
        gps_schema = w.register_msgdef("sensor_msgs/msg/NavSatFix", NAVSATFIX)
        for i in range(N_FRAMES):
            stamp = {"sec": t0 + i, "nanosec": 0}
            w.write_message(
                "/cam/compressed",
                img_schema,
                {"header": {"stamp": stamp, "frame_id": "cam"}, "format": "jpeg", "data": frames[i]},
                log_time=(t0 + i) * 10**9,
            )
            lat, lon, alt = _fix(i)
            status = -1 if i == 3 else 0  # one fix without a position lock must be skipped
            w.write_message(
                "/fix",
                gps_schema,
                {
                    "header": {"stamp": stamp, "frame_id": "gps"},
                    "status": {"status": status, "service": 1},
                    "latitude": lat,
                    "longitude": lon,
                    "altitude": alt,
                    "position_covariance": [0.0] * 9,
                    "position_covariance_type": 0,
                },
                log_time=(t0 + i) * 10**9,
            )
        w.finish()
    return frames


def test_foxglove_images_and_location_fixes(tmp_path: Path) -> None:
    log = tmp_path / "flight.mcap"
    frames = _write_foxglove(log)
    art = ingest_mcap(log, tmp_path / "run" / "images", tmp_path / "run")
    assert art.source == "mcap"
    assert [r.name for r in art.images] == [f"{i:05d}.jpg" for i in range(N_FRAMES)]
    # bytes are kept unchanged
    assert [r.sha256 for r in art.images] == [sha256_bytes(b) for b in frames]
    assert [r.timestamp for r in art.images] == pytest.approx([1_700_000_000 + i for i in range(N_FRAMES)])
    assert (art.images[0].width, art.images[0].height) == (64, 48)
    assert len(art.gps) == 2 * N_FRAMES
    assert art.gps[0].latitude == pytest.approx(LAT0) and art.gps[0].altitude == pytest.approx(ALT0)
    # the fix at t0+3.5 s is nearest to frame 3 or 4 (tie broken to the earlier one)
    assert art.gps[7].t == pytest.approx(1_700_000_003.5)
    assert art.gps[6].image == "00003.jpg"
    assert art.summary["image_messages"] == N_FRAMES


def test_ros2_subsampled_by_time_and_distance(tmp_path: Path) -> None:
    log = tmp_path / "bag.mcap"
    _write_ros2(log)
    gps = read_gps(log)
    assert len(gps) == N_FRAMES - 1  # the no-fix message is dropped
    # every 2.5 s: frames 0, 3, 6, 9
    by_time = ingest_mcap(log, tmp_path / "a" / "images", tmp_path / "a", McapConfig(min_interval_s=2.5))
    assert [r.timestamp - 1_700_000_000 for r in by_time.images] == pytest.approx([0, 3, 6, 9])
    # every 5 m at 2 m/s: frames 0, 3 (6 m), 6, 9
    by_dist = ingest_mcap(log, tmp_path / "b" / "images", tmp_path / "b", McapConfig(min_distance_m=5.0))
    assert [r.timestamp - 1_700_000_000 for r in by_dist.images] == pytest.approx([0, 3, 6, 9])
    by_dist7 = ingest_mcap(log, tmp_path / "c" / "images", tmp_path / "c", McapConfig(min_distance_m=7.0))
    assert [r.timestamp - 1_700_000_000 for r in by_dist7.images] == pytest.approx([0, 4, 8])
    capped = ingest_mcap(log, tmp_path / "d" / "images", tmp_path / "d", McapConfig(max_images=4))
    assert len(capped.images) == 4
    assert len(by_time.gps) == N_FRAMES - 1 and by_time.gps[-1].image == "00003.jpg"


def test_bad_logs_are_input_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="does not exist"):
        ingest_mcap(tmp_path / "none.mcap", tmp_path / "i", tmp_path)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all" * 10)
    with pytest.raises(InputError, match="junk.mcap"):
        ingest_mcap(junk, tmp_path / "i", tmp_path)
    log = tmp_path / "fox.mcap"
    _write_foxglove(log)
    with pytest.raises(InputError, match="no compressed-image topic"):
        ingest_mcap(log, tmp_path / "i", tmp_path, McapConfig(image_topics=["/other"]))
