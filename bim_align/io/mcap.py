"""Surveys from MCAP logs: compressed images and GPS fixes into a survey folder.

Reads ``foxglove.CompressedImage`` (protobuf) and ROS 2 ``sensor_msgs/msg/CompressedImage``
messages, and GPS fixes from ``sensor_msgs/msg/NavSatFix`` or ``foxglove.LocationFix``. Images are
written unchanged (no re-encoding) in time order, subsampled by time and/or by distance travelled
(distance needs GPS), and the fixes are kept in the ``SurveyArtifact`` for later priors.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from bim_align.artifacts import GpsFix, SurveyArtifact
from bim_align.configbase import StageConfig
from bim_align.errors import InputError
from bim_align.run_folder import atomic_dir

IMAGE_SCHEMAS = {"foxglove.CompressedImage", "sensor_msgs/msg/CompressedImage"}
GPS_SCHEMAS = {"sensor_msgs/msg/NavSatFix", "foxglove.LocationFix"}
_EARTH_RADIUS_M = 6_371_008.8  # mean Earth radius; the local flat-earth distance is plenty at survey scale


class McapConfig(StageConfig):
    image_topics: list[str] = Field(default_factory=list)
    """Image topics to read (empty: every compressed-image topic)."""
    gps_topics: list[str] = Field(default_factory=list)
    """GPS topics to read (empty: every NavSatFix / LocationFix topic)."""
    min_interval_s: float = Field(0.0, ge=0)
    """Keep an image only when at least this long after the last kept one of its topic (0: no limit)."""
    min_distance_m: float = Field(0.0, ge=0)
    """Keep an image only when the GPS position moved at least this far since the last kept one (0: off)."""
    max_images: int | None = Field(None, ge=1)
    """Stop after this many kept images (None: all)."""


@dataclass
class _Fix:
    t: float
    lat: float
    lon: float
    alt: float


def _stamp(msg: Any, log_time_ns: int) -> float:
    """Message time in seconds: the header/timestamp field, else the log time."""
    t = 0.0
    header = getattr(msg, "header", None)
    if header is not None and getattr(header, "stamp", None) is not None:
        t = float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9
    elif getattr(msg, "timestamp", None) is not None:
        t = float(msg.timestamp.seconds) + float(msg.timestamp.nanos) * 1e-9
    return t if t > 0 else log_time_ns * 1e-9


def _suffix(fmt: str) -> str:
    f = fmt.lower()
    if "png" in f:
        return ".png"
    if "webp" in f:
        return ".webp"
    return ".jpg"


def _decoders() -> list[Any]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoder
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoder

    return [ProtobufDecoder(), Ros2Decoder()]


def _topics(reader: Any, schemas: set[str], wanted: list[str]) -> list[str]:
    summary = reader.get_summary()
    if summary is None:
        return list(wanted)
    found = [
        ch.topic
        for ch in summary.channels.values()
        if summary.schemas.get(ch.schema_id) is not None and summary.schemas[ch.schema_id].name in schemas
    ]
    return [t for t in found if not wanted or t in wanted]


def image_topics(path: str | Path, cfg: McapConfig | None = None) -> list[str]:
    """The log's compressed-image topics (from its summary: cheap); ``InputError`` naming the log if none."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    cfg = cfg or McapConfig()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"MCAP file {path} does not exist")
    try:
        with open(path, "rb") as f:
            topics = _topics(make_reader(f, decoder_factories=_decoders()), IMAGE_SCHEMAS, cfg.image_topics)
    except McapError as e:
        raise InputError(f"MCAP file {path} cannot be read ({e}); is it a complete .mcap log?") from e
    if not topics:
        raise InputError(
            f"MCAP file {path} has no compressed-image topic ({' or '.join(sorted(IMAGE_SCHEMAS))})"
            + (f" among {cfg.image_topics}" if cfg.image_topics else "")
        )
    return topics


def _local_xyz(fixes: list[_Fix], lat0: float, lon0: float) -> np.ndarray:
    """East/north/up metres around (lat0, lon0) (equirectangular: fine over a site's extent)."""
    lat = np.radians([f.lat for f in fixes])
    lon = np.radians([f.lon for f in fixes])
    e = (lon - math.radians(lon0)) * math.cos(math.radians(lat0)) * _EARTH_RADIUS_M
    n = (lat - math.radians(lat0)) * _EARTH_RADIUS_M
    return np.stack([e, n, np.array([f.alt for f in fixes])], axis=1)


def read_gps(path: str | Path, cfg: McapConfig | None = None) -> list[GpsFix]:
    """Every GPS fix of the log, in time order (fixes without a position are skipped)."""
    from mcap.reader import make_reader

    cfg = cfg or McapConfig()
    fixes: list[GpsFix] = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=_decoders())
        topics = _topics(reader, GPS_SCHEMAS, cfg.gps_topics)
        if not topics:
            return []
        for schema, _channel, message, msg in reader.iter_decoded_messages(topics=topics):
            if schema is None or schema.name not in GPS_SCHEMAS:
                continue
            if schema.name == "sensor_msgs/msg/NavSatFix" and int(getattr(msg.status, "status", 0)) < 0:
                continue  # STATUS_NO_FIX
            lat, lon, alt = float(msg.latitude), float(msg.longitude), float(msg.altitude)
            if not all(math.isfinite(v) for v in (lat, lon, alt)):
                continue
            fixes.append(GpsFix(t=_stamp(msg, message.log_time), latitude=lat, longitude=lon, altitude=alt))
    fixes.sort(key=lambda g: g.t)
    return fixes


def _position_at(fixes: list[GpsFix], xyz: np.ndarray, times: np.ndarray, t: float) -> np.ndarray:
    """GPS position at time t, linearly interpolated (held at the ends)."""
    return np.array([np.interp(t, times, xyz[:, k]) for k in range(3)])


def ingest_mcap(
    path: str | Path, image_dir: str | Path, run_dir: str | Path, cfg: McapConfig | None = None
) -> SurveyArtifact:
    """Write the log's (subsampled) images into ``image_dir`` and describe them as a survey."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    from bim_align.io.images import scan_survey

    t0 = time.perf_counter()
    cfg = cfg or McapConfig()
    path = Path(path)
    if not path.is_file():
        raise InputError(f"MCAP file {path} does not exist")
    try:
        gps = read_gps(path, cfg)
    except McapError as e:
        raise InputError(f"MCAP file {path} cannot be read ({e}); is it a complete .mcap log?") from e
    if cfg.min_distance_m > 0 and len(gps) < 2:
        raise InputError(
            f"MCAP file {path} has {len(gps)} GPS fix(es); distance subsampling "
            f"(min_distance_m={cfg.min_distance_m}) needs a GPS track; subsample by time instead"
        )
    gps_times = np.array([g.t for g in gps])
    gps_xyz = (
        _local_xyz(
            [_Fix(g.t, g.latitude, g.longitude, g.altitude) for g in gps], gps[0].latitude, gps[0].longitude
        )
        if gps
        else np.zeros((0, 3))
    )

    seen = 0
    kept: list[tuple[str, float]] = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=_decoders())
        topics = _topics(reader, IMAGE_SCHEMAS, cfg.image_topics)
        if not topics:
            raise InputError(
                f"MCAP file {path} has no compressed-image topic "
                f"({' or '.join(sorted(IMAGE_SCHEMAS))})"
                + (f" among {cfg.image_topics}" if cfg.image_topics else "")
            )
        prefix = {
            t: (re.sub(r"[^A-Za-z0-9]+", "_", t).strip("_") + "_") if len(topics) > 1 else "" for t in topics
        }
        last_t: dict[str, float] = {}
        last_pos: dict[str, np.ndarray] = {}
        with atomic_dir(image_dir) as tmp:
            try:
                for schema, channel, message, msg in reader.iter_decoded_messages(topics=topics):
                    if schema is None or schema.name not in IMAGE_SCHEMAS:
                        continue
                    seen += 1
                    topic = channel.topic
                    t = _stamp(msg, message.log_time)
                    if cfg.min_interval_s > 0 and topic in last_t and t - last_t[topic] < cfg.min_interval_s:
                        continue
                    pos = _position_at(gps, gps_xyz, gps_times, t) if gps else None
                    if (
                        cfg.min_distance_m > 0
                        and pos is not None
                        and topic in last_pos
                        and float(np.linalg.norm(pos - last_pos[topic])) < cfg.min_distance_m
                    ):
                        continue
                    name = f"{prefix[topic]}{len(kept):05d}{_suffix(str(msg.format))}"
                    (tmp / name).write_bytes(bytes(msg.data))
                    kept.append((name, t))
                    last_t[topic] = t
                    if pos is not None:
                        last_pos[topic] = pos
                    if cfg.max_images is not None and len(kept) >= cfg.max_images:
                        break
            except McapError as e:
                raise InputError(f"MCAP file {path} is damaged ({e}); re-export the log") from e
    art = scan_survey(image_dir, run_dir, source="mcap")
    times = dict(kept)
    for rec in art.images:
        rec.timestamp = times.get(rec.name)
    # Each fix remembers the kept image nearest in time (a GPS prior per photo later).
    if kept:
        k_names = [n for n, _ in kept]
        k_times = np.array([t for _, t in kept])
        for g in gps:
            g.image = k_names[int(np.argmin(np.abs(k_times - g.t)))]
    art.gps = gps
    art.summary.update(
        {
            "mcap": str(path.resolve()),
            "image_messages": seen,
            "kept": len(kept),
            "gps_fixes": len(gps),
            "topics": topics,
        }
    )
    art.wall_s = time.perf_counter() - t0
    return art
