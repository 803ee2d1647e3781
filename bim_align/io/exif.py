"""EXIF of survey photos: camera make/model, focal length and GPS position (PIL, header only).

``read_exif`` never decodes pixels and never raises on a broken EXIF block (the photo just loses
that information). The focal length in pixels follows COLMAP's own rule for the 35 mm-equivalent
tag (diagonal equivalence), so our fallback and COLMAP's prior agree. ``exif_bytes`` and
``insert_exif`` write the same tags (tests and synthetic surveys with GPS), without re-encoding.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_MAKE, _MODEL = 0x010F, 0x0110
_FOCAL_MM, _FOCAL_35MM, _DATETIME_ORIGINAL = 0x920A, 0xA405, 0x9003
_FOCAL_PLANE_XRES, _FOCAL_PLANE_UNIT = 0xA20E, 0xA210
_LAT_REF, _LAT, _LON_REF, _LON, _ALT_REF, _ALT = 1, 2, 3, 4, 5, 6
_FULL_FRAME_DIAG_MM = math.hypot(36.0, 24.0)
_UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0}  # FocalPlaneResolutionUnit: inch, cm, mm -> mm per unit


@dataclass(frozen=True)
class GpsPosition:
    """WGS84 latitude/longitude in degrees, altitude in metres above sea level (EXIF's reference)."""

    latitude: float
    longitude: float
    altitude: float


@dataclass(frozen=True)
class ExifInfo:
    """What a photo's EXIF says (every field None when absent)."""

    width: int
    height: int
    make: str | None = None
    model: str | None = None
    focal_px: float | None = None
    """Focal length in pixels at (width, height): from the 35 mm-equivalent tag, else focal mm and focal-plane resolution."""
    gps: GpsPosition | None = None
    timestamp: float | None = None
    """DateTimeOriginal as seconds since the epoch (read as UTC; EXIF stores no zone)."""

    @property
    def camera(self) -> str | None:
        """'make model' when either is known (the grouping key's camera part)."""
        return " ".join(x for x in (self.make, self.model) if x) or None


def _float(v: Any) -> float | None:
    try:
        f = float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return f if math.isfinite(f) else None


def _dms(v: Any) -> float | None:
    """Degrees from EXIF's (degrees, minutes, seconds) rationals."""
    try:
        d, m, s = (float(x) for x in v)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    out = d + m / 60.0 + s / 3600.0
    return out if math.isfinite(out) else None


def _text(v: Any) -> str | None:
    s = str(v).strip("\x00 ") if v is not None else ""
    return s or None


def focal_px_from_35mm(f35_mm: float, width: int, height: int) -> float:
    """Pixels from a 35 mm-equivalent focal length: the photo's diagonal stands for 43.3 mm (COLMAP's rule)."""
    return float(f35_mm) * math.hypot(width, height) / _FULL_FRAME_DIAG_MM


def _focal_px(sub: Any, width: int, height: int) -> float | None:
    f35 = _float(sub.get(_FOCAL_35MM))
    if f35 and f35 > 0:
        return focal_px_from_35mm(f35, width, height)
    f_mm, xres = _float(sub.get(_FOCAL_MM)), _float(sub.get(_FOCAL_PLANE_XRES))
    unit = _UNIT_MM.get(int(sub.get(_FOCAL_PLANE_UNIT, 2) or 2))
    if f_mm and xres and unit and f_mm > 0 and xres > 0:
        return f_mm * xres / unit  # focal-plane pixels per mm at the stored size
    return None


def _gps(gps: Any) -> GpsPosition | None:
    lat, lon = _dms(gps.get(_LAT)), _dms(gps.get(_LON))
    if lat is None or lon is None:
        return None
    if str(gps.get(_LAT_REF, "N")).strip("\x00 ").upper() == "S":
        lat = -lat
    if str(gps.get(_LON_REF, "E")).strip("\x00 ").upper() == "W":
        lon = -lon
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        return None
    alt = _float(gps.get(_ALT)) or 0.0
    ref = gps.get(_ALT_REF, 0)
    if (ref[0] if isinstance(ref, bytes) and ref else ref) == 1:
        alt = -alt  # below sea level
    return GpsPosition(lat, lon, alt)


def _timestamp(sub: Any) -> float | None:
    s = _text(sub.get(_DATETIME_ORIGINAL))
    if not s:
        return None
    try:
        return datetime.strptime(s[:19], "%Y:%m:%d %H:%M:%S").replace(tzinfo=UTC).timestamp()
    except ValueError:
        return None


def read_exif(path: str | Path) -> ExifInfo:
    """The photo's EXIF; ``ExifInfo(0, 0)`` when the file cannot be opened as an image."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = (int(v) for v in im.size)
            exif = im.getexif()
    except Exception:  # noqa: BLE001 - PIL raises anything on a malformed file; the scan reports those
        return ExifInfo(0, 0)
    try:
        sub = exif.get_ifd(_EXIF_IFD)
        gps = exif.get_ifd(_GPS_IFD)
        merged = {**{k: v for k, v in exif.items() if k in (_FOCAL_35MM, _FOCAL_MM)}, **sub}
        return ExifInfo(
            w,
            h,
            _text(exif.get(_MAKE)),
            _text(exif.get(_MODEL)),
            _focal_px(merged, w, h),
            _gps(gps) if gps else None,
            _timestamp(sub),
        )
    except Exception:  # noqa: BLE001 - a broken EXIF block only loses what it held
        return ExifInfo(w, h)


def _rational_dms(deg: float) -> tuple[float, float, float]:
    deg = abs(deg)
    d = math.floor(deg)
    m = math.floor((deg - d) * 60.0)
    return float(d), float(m), round((deg - d - m / 60.0) * 3600.0, 6)


def exif_bytes(
    *,
    make: str | None = None,
    model: str | None = None,
    focal_35mm: float | None = None,
    gps: GpsPosition | None = None,
) -> bytes:
    """An EXIF block (``b'Exif\\0\\0' + TIFF``) with the given tags, as PIL writes it."""
    from PIL import Image

    ex = Image.Exif()
    if make:
        ex[_MAKE] = make
    if model:
        ex[_MODEL] = model
    if focal_35mm:
        ex.get_ifd(_EXIF_IFD)[_FOCAL_35MM] = round(focal_35mm)
    if gps is not None:
        g = ex.get_ifd(_GPS_IFD)
        g[_LAT_REF], g[_LAT] = ("N" if gps.latitude >= 0 else "S"), _rational_dms(gps.latitude)
        g[_LON_REF], g[_LON] = ("E" if gps.longitude >= 0 else "W"), _rational_dms(gps.longitude)
        g[_ALT_REF], g[_ALT] = (0 if gps.altitude >= 0 else 1), round(abs(gps.altitude), 4)
    return ex.tobytes()


def insert_exif(jpeg: bytes, exif: bytes) -> bytes:
    """The JPEG with ``exif`` as its APP1 segment right after SOI (pixels untouched, no re-encoding).

    An existing EXIF APP1 segment is dropped, so a photo never carries two.
    """
    if jpeg[:2] != b"\xff\xd8":
        raise ValueError("insert_exif: not a JPEG (no SOI marker)")
    if len(exif) + 2 > 0xFFFF:
        raise ValueError(f"insert_exif: EXIF block of {len(exif)} bytes does not fit one APP1 segment")
    out, i = bytearray(jpeg[:2]), 2
    out += b"\xff\xe1" + (len(exif) + 2).to_bytes(2, "big") + exif
    # Copy the header segments, skipping an old EXIF APP1; the rest (from SOS on) verbatim.
    while i + 4 <= len(jpeg) and jpeg[i] == 0xFF and jpeg[i + 1] not in (0xDA, 0xD9):
        n = int.from_bytes(jpeg[i + 2 : i + 4], "big")
        seg = jpeg[i : i + 2 + n]
        if not (jpeg[i + 1] == 0xE1 and seg[4:10] == b"Exif\x00\x00"):
            out += seg
        i += 2 + n
    return bytes(out + jpeg[i:])
