"""Camera poses for tests: the library's ``look_at`` and a pinhole ``Camera`` built on it."""

from __future__ import annotations

import numpy as np

from bim_align.cameras import Camera
from bim_align.geometry import look_at

__all__ = ["element_boxes", "look_at", "look_at_camera", "pinhole_K"]


def pinhole_K(f: float, width: int, height: int) -> np.ndarray:
    """3x3 intrinsics with focal ``f`` px and the principal point at the image centre."""
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at_camera(
    name: str, centre, target, f: float = 500.0, width: int = 640, height: int = 480, up=(0.0, 0.0, 1.0)
) -> Camera:
    """A pinhole ``Camera`` at ``centre`` facing ``target`` (OpenCV axes, ``up`` the world's up)."""
    M = look_at(np.asarray(centre, float), np.asarray(target, float), np.asarray(up, float))
    return Camera(name, pinhole_K(f, width, height), M, width, height)


def element_boxes(boxes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, face_element) of axis-aligned boxes ``[(lo, hi), ...]``, box k being element k."""
    from bim_align.synthetic.building import box_mesh

    V, F, fe = [], [], []
    n = 0
    for k, (lo, hi) in enumerate(boxes):
        v, f = box_mesh(np.asarray(lo, float), np.asarray(hi, float))
        V.append(v)
        F.append(f + n)
        fe.append(np.full(len(f), k))
        n += len(v)
    return np.vstack(V), np.vstack(F), np.concatenate(fe)
