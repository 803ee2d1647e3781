"""Survey photos: find, validate and describe them (``survey.json``).

Every photo's header is read first (size, camera, EXIF focal length; pixels are not decoded), so an
image over the pixel limit is refused in milliseconds, naming it, before a decoder allocates
gigabytes for it. Unreadable or corrupt files are skipped and listed with the reason; a survey with
fewer than ``min_images`` usable photos is an ``InputError`` naming the folder. Photos of another
size or camera than the main group are kept and reported (``summary.size_groups`` and
``summary.warnings`` in ``survey.json``): a shared-intrinsics SfM cannot use them.
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bim_align.artifacts import FileRef, ImageRecord, SkippedFile, SurveyArtifact
from bim_align.errors import InputError
from bim_align.hashing import sha256_bytes

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"}
DEFAULT_MAX_IMAGE_PIXELS = 200_000_000
"""The default of ``InputConfig.max_image_megapixels`` (200 MP)."""
MIN_SIDE_PX = 16

# In a JPEG's entropy-coded data 0xFF is followed by 0x00 (stuffing), 0xFF (fill) or a restart
# marker; any other byte after it is the next marker.
_NEXT_MARKER = re.compile(rb"\xff[^\x00\xff\xd0-\xd7]")
_PIL_LOCK = threading.Lock()


@dataclass(frozen=True)
class ImageHeader:
    """What a photo's header says, read without decoding its pixels."""

    name: str
    width: int
    height: int
    format: str
    camera: str | None = None
    """EXIF make and model, when present."""
    focal_px: float | None = None
    """Focal length in pixels from EXIF's 35 mm-equivalent focal length, when present."""

    @property
    def pixels(self) -> int:
        return self.width * self.height


@contextlib.contextmanager
def _header_only() -> Iterator[Any]:
    """PIL with its own decompression-bomb check off: ours (``check_pixel_limit``) is configurable.

    Only headers are read inside, so the unprotected window is short; the lock keeps two threads
    from restoring each other's value."""
    from PIL import Image

    with _PIL_LOCK:
        old = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None
        try:
            yield Image
        finally:
            Image.MAX_IMAGE_PIXELS = old


def read_image_header(path: str | Path) -> tuple[ImageHeader | None, str | None]:
    """The photo's header (lazy PIL open: the pixels are never decoded); (None, reason) if unreadable."""
    path = Path(path)
    try:
        if path.stat().st_size == 0:
            return None, "empty file"
        with _header_only() as Image, Image.open(path) as im:
            w, h = (int(v) for v in im.size)
            fmt = str(im.format or path.suffix.lstrip(".").upper())
            camera, focal = _exif_camera(im, w)
    except Exception as e:  # noqa: BLE001 - PIL's plugins raise anything on a malformed header
        return None, f"cannot be read as an image ({type(e).__name__}: {e})"
    return ImageHeader(path.name, w, h, fmt, camera, focal), None


# Formats whose getexif() reads the header only; PNG's decodes the whole image to look past IDAT.
_EXIF_IN_HEADER = {"JPEG", "MPO", "TIFF", "WEBP"}


def _exif_camera(im: Any, width: int) -> tuple[str | None, float | None]:
    from PIL import Image

    try:
        if im.format in _EXIF_IN_HEADER:
            exif = im.getexif()
        else:  # an eXIf chunk before the pixel data is in info after the lazy open; later ones are not read
            exif = Image.Exif()
            if im.info.get("exif"):
                exif.load(im.info["exif"])
        sub = exif.get_ifd(0x8769) if hasattr(exif, "get_ifd") else {}
        f35 = sub.get(0xA405) or exif.get(0xA405)
        make, model = (str(exif.get(t) or "").strip("\x00 ") for t in (0x010F, 0x0110))
    except Exception:  # noqa: BLE001 - a broken EXIF block only loses the camera name and focal length
        return None, None
    camera = " ".join(x for x in (make, model) if x) or None
    return camera, (float(f35) / 36.0 * width if f35 else None)


def check_pixel_limit(
    path: str | Path, header: ImageHeader, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> None:
    """Refuse a photo over the pixel limit, from its header alone (a 2.6 MB PNG can hold 900 MP)."""
    if header.pixels > max_pixels:
        raise InputError(
            f"{path}: {header.width}x{header.height} = {header.pixels / 1e6:.0f} MP is over the limit of "
            f"{max_pixels / 1e6:g} MP (read from the header; not decoded); downscale or remove this image, "
            "or raise inputs.max_image_megapixels in the config"
        )


def jpeg_end(data: bytes) -> int | None:
    """Offset just past the primary image's end-of-image marker, or None when the data stops before it.

    Walks the marker segments (so an EXIF thumbnail's own end marker does not count) and the
    entropy-coded scans; whatever follows the end marker is a trailer that phones and drones append.
    """
    n = len(data)
    if n < 4 or data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 1 < n:
        if data[i] != 0xFF:
            return None
        m = data[i + 1]
        if m == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if m == 0xD9:
            return i + 2
        if m == 0x01 or 0xD0 <= m <= 0xD7:  # markers without a length
            i += 2
            continue
        if i + 4 > n:
            return None
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
        if m == 0xDA:  # start of scan: entropy-coded data runs to the next marker
            nxt = _NEXT_MARKER.search(data, i)
            if nxt is None:
                return None
            i = nxt.start()
    return None


def check_image_bytes(name: str, data: bytes) -> tuple[np.ndarray | None, str | None]:
    """Decode an image; return (image, None) or (None, reason). JPEG trailers after the image are fine."""
    if len(data) == 0:
        return None, "empty file"
    suffix = Path(name).suffix.lower()
    if (
        suffix in (".jpg", ".jpeg")
        and jpeg_end(data) is None
        and not data.rstrip(b"\x00").endswith(b"\xff\xd9")
    ):
        return None, "truncated JPEG (the image data ends before its end-of-image marker)"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None, "cannot be decoded as an image"
    if img.shape[0] < MIN_SIDE_PX or img.shape[1] < MIN_SIDE_PX:
        return None, f"too small ({img.shape[1]}x{img.shape[0]})"
    return img, None


def image_files(image_dir: str | Path) -> tuple[list[Path], list[SkippedFile]]:
    """The candidate photo files of a survey folder (sorted), and the other files as skipped."""
    image_dir = Path(image_dir)
    if not image_dir.is_dir():
        raise InputError(f"survey folder {image_dir} does not exist or is not a folder")
    files: list[Path] = []
    skipped: list[SkippedFile] = []
    for p in sorted(image_dir.iterdir()):
        if p.name.startswith(".") or p.is_dir():
            continue
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            skipped.append(SkippedFile(name=p.name, reason=f"not an image file ({p.suffix or 'no suffix'})"))
            continue
        files.append(p)
    return files, skipped


def scan_headers(
    image_dir: str | Path, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS
) -> tuple[list[ImageHeader], list[SkippedFile]]:
    """Every photo's header, without decoding; raises ``InputError`` naming a photo over the pixel limit."""
    files, skipped = image_files(image_dir)
    headers = [header for _, header in checked_headers(files, skipped, max_pixels)]
    return headers, skipped


def checked_headers(
    files: list[Path], skipped: list[SkippedFile], max_pixels: int
) -> Iterator[tuple[Path, ImageHeader]]:
    """Each photo with its header, checked against the pixel limit before anything decodes it.

    A photo whose header cannot be read is appended to ``skipped``; one over ``max_pixels`` raises
    ``InputError`` naming it."""
    for p in files:
        header, reason = read_image_header(p)
        if header is None:
            skipped.append(SkippedFile(name=p.name, reason=reason or "unreadable"))
            continue
        check_pixel_limit(p, header, max_pixels)
        yield p, header


def size_groups(items: list[tuple[str, int, int, str | None]]) -> list[dict[str, Any]]:
    """(name, width, height, camera) grouped by size and camera, largest group first.

    Every group but the largest lists its image names (the largest is "everything else")."""
    groups: dict[tuple[int, int, str | None], list[str]] = {}
    for name, w, h, cam in items:
        groups.setdefault((w, h, cam), []).append(name)
    ordered = sorted(groups.items(), key=lambda kv: (-len(kv[1]), kv[0][0], kv[0][1], kv[0][2] or ""))
    return [
        {"width": w, "height": h, "camera": cam, "count": len(names), **({"images": names} if k else {})}
        for k, ((w, h, cam), names) in enumerate(ordered)
    ]


def size_warnings(groups: list[dict[str, Any]]) -> list[str]:
    """What a person must know about photos outside the main size/camera group."""
    if len(groups) < 2:
        return []
    main = groups[0]
    out: list[str] = []
    other_size = [g for g in groups[1:] if (g["width"], g["height"]) != (main["width"], main["height"])]
    if other_size:
        names = [n for g in other_size for n in g["images"]]
        sizes = sorted({f"{g['width']}x{g['height']}" for g in other_size})
        out.append(
            f"{len(names)} photo(s) are {', '.join(sizes)} while the other {main['count']} are "
            f"{main['width']}x{main['height']} ({', '.join(names[:10])}{', ...' if len(names) > 10 else ''}); "
            "they get their own COLMAP camera (SfM groups photos by EXIF camera and size; "
            "sfm.single_camera: true would share one set of intrinsics within a size)"
        )
    cameras = sorted({str(g["camera"]) for g in groups if g["camera"]})
    if len(cameras) > 1:
        out.append(
            f"the photos come from {len(cameras)} cameras ({', '.join(cameras)}); each gets its own COLMAP "
            "camera (sfm.single_camera: true would share one set of intrinsics among them)"
        )
    return out


def scan_survey(
    image_dir: str | Path,
    run_dir: str | Path,
    *,
    min_images: int = 3,
    source: str = "folder",
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
) -> SurveyArtifact:
    """Describe the photos in ``image_dir``: names, sha256, sizes; list the skipped ones.

    Each photo's header is checked against ``max_pixels`` before it is decoded (``InputError``
    naming the photo); ``summary`` reports the size/camera groups and warnings about them.
    """
    t0 = time.perf_counter()
    image_dir = Path(image_dir).resolve()
    files, skipped = image_files(image_dir)
    records: list[ImageRecord] = []
    cameras: dict[str, str | None] = {}
    for p, header in checked_headers(files, skipped, max_pixels):
        try:
            data = p.read_bytes()
        except OSError as e:
            skipped.append(SkippedFile(name=p.name, reason=f"unreadable: {e}"))
            continue
        img, reason = check_image_bytes(p.name, data)
        if img is None:
            skipped.append(SkippedFile(name=p.name, reason=reason or "unreadable"))
            continue
        h, w = img.shape[:2]
        del img
        cameras[p.name] = header.camera
        focal = header.focal_px * w / header.width if header.focal_px else None  # EXIF-rotated decode
        records.append(
            ImageRecord(
                name=p.name, sha256=sha256_bytes(data), width=w, height=h, bytes=len(data), focal_px=focal
            )
        )
    if len(records) < min_images:
        detail = "; ".join(f"{s.name}: {s.reason}" for s in skipped[:10])
        raise InputError(
            f"survey {image_dir} has {len(records)} usable image(s), at least {min_images} are needed"
            + (f" (skipped: {detail})" if detail else "")
        )
    art = SurveyArtifact(
        run_dir=str(Path(run_dir).resolve()),
        image_dir=str(image_dir),
        source=source,
        images=records,
        skipped=skipped,
    )
    groups = size_groups([(r.name, r.width, r.height, cameras.get(r.name)) for r in records])
    art.summary = {
        "images": len(records),
        "skipped": len(skipped),
        "size_groups": groups,
        "warnings": size_warnings(groups),
    }
    art.wall_s = time.perf_counter() - t0
    return art


def write_survey(art: SurveyArtifact, path: str | Path) -> SurveyArtifact:
    from bim_align.run_folder import write_json_atomic

    write_json_atomic(path, art.model_dump(mode="json"))
    art.files["survey"] = FileRef.of(path, art.run_dir)
    return art


# --- decoding to a pixel budget -------------------------------------------------------------------

_JPEG_SUFFIXES = {".jpg", ".jpeg"}
_REDUCED_COLOR = {
    1: cv2.IMREAD_COLOR,
    2: cv2.IMREAD_REDUCED_COLOR_2,
    4: cv2.IMREAD_REDUCED_COLOR_4,
    8: cv2.IMREAD_REDUCED_COLOR_8,
}
_REDUCED_GRAY = {
    1: cv2.IMREAD_GRAYSCALE,
    2: cv2.IMREAD_REDUCED_GRAYSCALE_2,
    4: cv2.IMREAD_REDUCED_GRAYSCALE_4,
    8: cv2.IMREAD_REDUCED_GRAYSCALE_8,
}


def budget_size(width: int, height: int, max_long_side: int | None) -> tuple[int, int]:
    """(w, h) of an image of ``width`` x ``height`` whose long side is capped at ``max_long_side`` (None: as is)."""
    if max_long_side is None or max(width, height) <= max_long_side:
        return int(width), int(height)
    f = max_long_side / max(width, height)
    return max(1, round(width * f)), max(1, round(height * f))


def reduced_factor(full_long: int, full_short: int, want_long: int, want_short: int) -> int:
    """The largest JPEG DCT reduction (1, 2, 4, 8) whose output is still at least the wanted size."""
    for f in (8, 4, 2):
        if -(-full_long // f) >= want_long and -(-full_short // f) >= want_short:
            return f
    return 1


def read_image(
    path: str | Path,
    size: tuple[int, int] | None = None,
    *,
    max_long_side: int | None = None,
    gray: bool = False,
) -> np.ndarray:
    """A photo decoded straight to its working size: RGB (or grey) uint8 [h, w(, 3)].

    ``size`` = (w, h) exactly, or ``max_long_side`` caps the long side (aspect kept); neither: as stored.
    A JPEG is decoded at 1/2, 1/4 or 1/8 scale by libjpeg's DCT reduction (``IMREAD_REDUCED_*``)
    when that still covers the wanted size, so a 20 MP photo never exists in memory at full size;
    other formats are decoded whole (one image at a time) and area-resized.
    """
    p = Path(path)
    factor = 1
    if (size is not None or max_long_side is not None) and p.suffix.lower() in _JPEG_SUFFIXES:
        header, _ = read_image_header(p)
        if header is not None:
            W, H = header.width, header.height
            if size is None:  # from the header: the decoded image's rounding must not change the size
                size = budget_size(W, H, max_long_side)
            factor = reduced_factor(max(W, H), min(W, H), max(size), min(size))
    flag = (_REDUCED_GRAY if gray else _REDUCED_COLOR)[factor]
    img = cv2.imread(str(p), flag)
    if img is None:
        raise InputError(
            f"image {p} cannot be read (missing, corrupt or not an image); check the survey folder"
        )
    if not gray:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if size is None and max_long_side is not None:
        size = budget_size(img.shape[1], img.shape[0], max_long_side)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        interp = cv2.INTER_AREA if size[0] < img.shape[1] else cv2.INTER_LINEAR
        img = cv2.resize(img, (int(size[0]), int(size[1])), interpolation=interp)
    return img
