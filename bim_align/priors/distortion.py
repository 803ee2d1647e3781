"""Photo pixels vs pinhole pixels for SfM cameras with lens distortion.

The priors live in the photo's own pixel grid (the trainer undistorts photos, masks and depth the
same way), while ray casting and point projection are pinhole. ``pinhole_pixels`` maps photo
pixels to where the same rays land in the pinhole image of ``cam.K``; ``pinhole_to_photo``
resamples a map computed in the pinhole image onto the photo grid. Pinhole cameras pass through.
"""

from __future__ import annotations

import cv2
import numpy as np

from bim_align.cameras import Camera


def opencv_coefficients(cam: Camera) -> np.ndarray | None:
    """OpenCV (k1, k2, p1, p2[, k3..]) of a COLMAP camera model, or None when it has no distortion."""
    p, m = list(cam.params), cam.model.upper()
    if m == "SIMPLE_RADIAL" and len(p) >= 4:
        d = [p[3], 0.0, 0.0, 0.0]
    elif m == "RADIAL" and len(p) >= 5:
        d = [p[3], p[4], 0.0, 0.0]
    elif m == "OPENCV" and len(p) >= 8:
        d = p[4:8]
    elif m == "FULL_OPENCV" and len(p) >= 12:
        d = p[4:8] + p[8:12]
    else:
        return None
    d = np.asarray(d, np.float64)
    return d if np.any(np.abs(d) > 0) else None


def pinhole_pixels(uv: np.ndarray, cam: Camera) -> np.ndarray:
    """Photo pixels (COLMAP convention, centres at +0.5) -> pinhole pixels of ``cam.K``."""
    uv = np.asarray(uv, np.float64).reshape(-1, 2)
    d = opencv_coefficients(cam)
    if d is None:
        return uv
    K = cam.K.copy()
    K[:2, 2] -= 0.5  # OpenCV puts pixel centres at integers
    out = cv2.undistortPoints((uv - 0.5).reshape(-1, 1, 2), K, d, P=K).reshape(-1, 2)
    return out + 0.5


def photo_grid(cam: Camera) -> np.ndarray:
    """[H*W,2] pinhole pixel positions of the photo's pixel centres (row-major)."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    return pinhole_pixels(np.stack([u.ravel(), v.ravel()], 1), cam)


def pinhole_to_photo(a: np.ndarray, cam: Camera, nearest: bool = True) -> np.ndarray:
    """Resample a map of the pinhole image onto the photo's pixel grid (no-op without distortion)."""
    if opencv_coefficients(cam) is None:
        return a
    g = photo_grid(cam).reshape(cam.height, cam.width, 2).astype(np.float32) - 0.5
    src = a.astype(np.uint8) if a.dtype == bool else a
    out = cv2.remap(src, g[..., 0], g[..., 1], cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.astype(bool) if a.dtype == bool else out
