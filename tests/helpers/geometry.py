"""Camera poses and box scenes for tests: the library's ``look_at``, a pinhole ``Camera`` built on it,
and what a survey of a few boxes would give (a ring of views, their depth maps, a cloud)."""

from __future__ import annotations

import numpy as np

from bim_align.cameras import Camera
from bim_align.geometry import look_at

__all__ = [
    "box_cloud",
    "box_depth_maps",
    "box_views",
    "element_boxes",
    "look_at",
    "look_at_camera",
    "pinhole_K",
    "ring_cameras",
]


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


def ring_cameras(
    target, n: int = 12, distance: float = 14.0, elevation: float = 0.5, phase: float = 0.5
) -> list[Camera]:
    """``n`` 200x150 views (60 deg field of view) on a ring around ``target``, ``elevation`` rad up,
    view k at azimuth 2 pi (k + ``phase``) / n."""
    from bim_align.synthetic.trajectory import intrinsics

    K = intrinsics(200, 150, 60.0)
    target = np.asarray(target, dtype=np.float64)
    cams = []
    for k in range(n):
        az = 2 * np.pi * (k + phase) / n
        C = target + distance * np.array(
            [np.cos(az) * np.cos(elevation), np.sin(az) * np.cos(elevation), np.sin(elevation)]
        )
        cams.append(Camera(f"{k:03d}.jpg", K.copy(), look_at(C, target), 200, 150))
    return cams


def box_depth_maps(cams: list[Camera], scene) -> dict[str, np.ndarray]:
    """z-depth of the as-built ``scene`` (boxes ``[(lo, hi), ...]`` and a ground far larger than the
    site) in each view, keyed by image name."""
    return {name: z for name, (z, _) in box_views(cams, scene).items()}


def box_views(cams: list[Camera], scene) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(z-depth float32, the box each pixel sees: its index in ``scene``, ``len(scene)`` the ground, -1
    nothing) of each view, keyed by image name; the ground is far larger than the site."""
    from bim_align.progress.visibility import ElementRaycaster

    V, F, fe = element_boxes([*scene, ((-60.0, -60.0, -0.01), (60.0, 60.0, 0.0))])
    caster = ElementRaycaster(V, F)
    out = {}
    for cam in cams:
        u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
        t, prim = caster.first_hits(o, d)
        z = np.where(prim >= 0, t * (d @ cam.R[2]), 0.0).reshape(cam.height, cam.width).astype(np.float32)
        box = np.where(prim >= 0, fe[np.maximum(prim, 0)], -1).reshape(cam.height, cam.width)
        out[cam.name] = (z, box)
    return out


def box_cloud(items, n: int = 60_000) -> np.ndarray:
    """[n,3] as-built points spread over the boxes' surfaces (area-weighted)."""
    from bim_align.progress.visibility import sample_elements

    V, F, fe = element_boxes(items)
    return sample_elements(V, F, fe, len(items), n, 1, 0).points
