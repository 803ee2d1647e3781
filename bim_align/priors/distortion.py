"""Photo pixels vs pinhole pixels for the priors (the lens model itself is ``bim_align.cameras``).

The priors live in the photo's own pixel grid (the trainer undistorts photos, masks and depth the
same way), while ray casting and point projection are pinhole. ``pinhole_pixels`` maps photo
pixels to where the same rays land in the pinhole image of ``cam.K``; ``pinhole_to_photo``
resamples a map computed in the pinhole image onto the photo grid. Pinhole cameras pass through.
"""

from __future__ import annotations

import numpy as np

from bim_align.cameras import Camera, distort_image, photo_grid_pinhole


def pinhole_pixels(uv: np.ndarray, cam: Camera) -> np.ndarray:
    """Photo pixels (COLMAP convention, centres at +0.5) -> pinhole pixels of ``cam.K``."""
    return cam.undistort_points(uv)


def photo_grid(cam: Camera) -> np.ndarray:
    """[H*W,2] pinhole pixel positions of the photo's pixel centres (row-major)."""
    return photo_grid_pinhole(cam)


def pinhole_to_photo(a: np.ndarray, cam: Camera, nearest: bool = True) -> np.ndarray:
    """Resample a map of the pinhole image onto the photo's pixel grid (no-op without distortion)."""
    return distort_image(a, cam, nearest=nearest)
