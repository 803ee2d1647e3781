"""Survey photos: find, validate and describe them (``survey.json``).

Unreadable or corrupt files are skipped and listed with the reason; a survey with fewer than
``min_images`` usable photos is an ``InputError`` naming the folder.
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from bim_align.artifacts import FileRef, ImageRecord, SkippedFile, SurveyArtifact
from bim_align.errors import InputError
from bim_align.hashing import sha256_bytes

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp"}


def _exif_focal_px(path: Path, width: int) -> float | None:
    """Focal length in pixels from EXIF's 35 mm-equivalent focal length, when present."""
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    try:
        with Image.open(path) as im:
            exif = im.getexif()
            sub = exif.get_ifd(0x8769) if hasattr(exif, "get_ifd") else {}
            f35 = sub.get(0xA405) or exif.get(0xA405)
            if f35:
                return float(f35) / 36.0 * width
    except Exception:
        return None
    return None


def check_image_bytes(name: str, data: bytes) -> tuple[np.ndarray | None, str | None]:
    """Decode an image; return (image, None) or (None, reason)."""
    if len(data) == 0:
        return None, "empty file"
    suffix = Path(name).suffix.lower()
    if suffix in (".jpg", ".jpeg") and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        return None, "truncated JPEG (no end-of-image marker)"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        return None, "cannot be decoded as an image"
    if img.shape[0] < 16 or img.shape[1] < 16:
        return None, f"too small ({img.shape[1]}x{img.shape[0]})"
    return img, None


def scan_survey(image_dir: str | Path, run_dir: str | Path, *, min_images: int = 3,
                source: str = "folder") -> SurveyArtifact:
    """Describe the photos in ``image_dir``: names, sha256, sizes; list the skipped ones."""
    t0 = time.perf_counter()
    image_dir = Path(image_dir).resolve()
    if not image_dir.is_dir():
        raise InputError(f"survey folder {image_dir} does not exist or is not a folder")
    records: list[ImageRecord] = []
    skipped: list[SkippedFile] = []
    for p in sorted(image_dir.iterdir()):
        if p.name.startswith(".") or p.is_dir():
            continue
        if p.suffix.lower() not in IMAGE_SUFFIXES:
            skipped.append(SkippedFile(name=p.name, reason=f"not an image file ({p.suffix or 'no suffix'})"))
            continue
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
        records.append(ImageRecord(name=p.name, sha256=sha256_bytes(data), width=w, height=h, bytes=len(data),
                                   focal_px=_exif_focal_px(p, w)))
    if len(records) < min_images:
        detail = "; ".join(f"{s.name}: {s.reason}" for s in skipped[:10])
        raise InputError(
            f"survey {image_dir} has {len(records)} usable image(s), at least {min_images} are needed"
            + (f" (skipped: {detail})" if detail else "")
        )
    art = SurveyArtifact(run_dir=str(Path(run_dir).resolve()), image_dir=str(image_dir), source=source,
                         images=records, skipped=skipped)
    art.summary = {"images": len(records), "skipped": len(skipped)}
    art.wall_s = time.perf_counter() - t0
    return art


def write_survey(art: SurveyArtifact, path: str | Path) -> SurveyArtifact:
    from bim_align.run_folder import write_json_atomic

    write_json_atomic(path, art.model_dump(mode="json"))
    art.files["survey"] = FileRef.of(path, art.run_dir)
    return art
