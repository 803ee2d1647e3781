"""Camera poses for tests: the library's ``look_at`` and a pinhole ``Camera`` built on it."""

from __future__ import annotations

import numpy as np

from bim_align.cameras import Camera
from bim_align.geometry import look_at

__all__ = ["look_at", "look_at_camera", "pinhole_K"]


def pinhole_K(f: float, width: int, height: int) -> np.ndarray:
    """3x3 intrinsics with focal ``f`` px and the principal point at the image centre."""
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at_camera(
    name: str, centre, target, f: float = 500.0, width: int = 640, height: int = 480, up=(0.0, 0.0, 1.0)
) -> Camera:
    """A pinhole ``Camera`` at ``centre`` facing ``target`` (OpenCV axes, ``up`` the world's up)."""
    M = look_at(np.asarray(centre, float), np.asarray(target, float), np.asarray(up, float))
    return Camera(name, pinhole_K(f, width, height), M, width, height)
