"""Headless pictures of the BIM coloured per element: a plan view and oblique views.

Orthographic ray casting (open3d's CPU ``RaycastingScene``, through ``ElementRaycaster``): one ray
per pixel gives the face seen there, so hidden surfaces are removed exactly with no display, GPU or
OpenGL context. Faces are shaded by the angle between their normal and a light from the viewer's
upper left, so the faces of one element stay distinguishable.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from bim_align.io.bim import axis_vector
from bim_align.progress.visibility import ElementRaycaster

BACKGROUND = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class View:
    name: str
    """'plan', 'oblique_sw', ..."""
    azimuth_deg: float
    """Direction the viewer looks from, about the up axis (0: from +x towards -x)."""
    elevation_deg: float
    """Height of the viewer above the horizon (90: straight down)."""


PLAN = View("plan", -90.0, 90.0)
OBLIQUES = (View("oblique_sw", 225.0, 35.0), View("oblique_ne", 45.0, 35.0))


@dataclass
class ViewImage:
    face: np.ndarray
    """[H,W] int64: the face seen at each pixel, -1 for background."""
    shade: np.ndarray
    """[H,W] float in [0.35, 1]: Lambert shading of that face."""
    extent_px: float
    """BIM units per pixel."""


def up_vector(up: str | Sequence[float] | np.ndarray | None) -> np.ndarray:
    """Unit up vector from an axis name ('z', '-y', ...), a 3-vector, or None (z)."""
    if up is None or isinstance(up, str):
        return axis_vector(up or "z")
    v = np.asarray(up, dtype=np.float64).reshape(3)
    return v / np.linalg.norm(v)


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the horizontal plane of ``up`` (right-handed with it)."""
    up = up / np.linalg.norm(up)
    ref = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - up * (ref @ up)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def view_basis(view: View, up: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, screen up, viewing direction) unit vectors of an orthographic view."""
    up = up / np.linalg.norm(up)
    e1, e2 = horizontal_basis(up)
    az, el = np.radians(view.azimuth_deg), np.radians(view.elevation_deg)
    towards_viewer = np.cos(el) * (np.cos(az) * e1 + np.sin(az) * e2) + np.sin(el) * up
    d = -towards_viewer
    if abs(view.elevation_deg) > 89.0:  # plan: the screen's up is the horizontal e2 direction
        right, sup = e1, e2
    else:
        right = np.cross(d, up)
        right /= np.linalg.norm(right)
        sup = np.cross(right, d)
    return right, sup, d


def render_faces(
    vertices: np.ndarray,
    faces: np.ndarray,
    view: View,
    up_axis: str | Sequence[float] | np.ndarray | None = "z",
    width: int = 640,
    caster: ElementRaycaster | None = None,
) -> ViewImage:
    """The face seen at every pixel of an orthographic ``view`` of the mesh, and its shading.

    The image is ``width`` pixels wide and as tall as the mesh's projected extent needs (5 % margin).
    """
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    up = up_vector(up_axis)
    right, sup, d = view_basis(view, up)
    centre = 0.5 * (V.min(0) + V.max(0))
    rel = V - centre
    u, v = rel @ right, rel @ sup
    half_w = 1.05 * max(float(np.abs(u).max()), 1e-9)
    half_h = 1.05 * max(float(np.abs(v).max()), 1e-9)
    px = 2.0 * half_w / width
    height = max(int(np.ceil(2.0 * half_h / px)), 8)
    caster = caster or ElementRaycaster(V, F)
    jj, ii = np.meshgrid(np.arange(width), np.arange(height))
    us = -half_w + (jj.ravel() + 0.5) * px
    vs = half_h - (ii.ravel() + 0.5) * px
    depth = float(np.linalg.norm(V.max(0) - V.min(0))) + 1.0
    origins = centre + us[:, None] * right + vs[:, None] * sup - depth * d
    _, prim = caster.first_hits(origins, np.broadcast_to(d, origins.shape).copy())
    face = prim.reshape(height, width)
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    light = -d + 0.6 * sup - 0.4 * right
    light /= np.linalg.norm(light)
    # Two-sided: BIM meshes do not always wind their faces outwards.
    lam = np.abs(n @ light)
    shade = np.where(face >= 0, 0.35 + 0.65 * lam[np.maximum(face, 0)], 1.0)
    return ViewImage(face, shade, px)


def element_outline(img: ViewImage, face_element: np.ndarray) -> np.ndarray:
    """[H,W] bool: pixels where the element seen changes (to another element or the background)."""
    el = np.where(img.face >= 0, np.asarray(face_element)[np.maximum(img.face, 0)], -1)
    edge = np.zeros(el.shape, bool)
    edge[:, 1:] |= el[:, 1:] != el[:, :-1]
    edge[1:, :] |= el[1:, :] != el[:-1, :]
    return edge


def colour_image(img: ViewImage, face_rgb: np.ndarray, face_element: np.ndarray | None = None) -> np.ndarray:
    """[H,W,3] float RGB: each pixel's face colour (``face_rgb`` [F,3] in 0-1) times its shading.

    With ``face_element``, element boundaries are drawn dark, so neighbours of one status stay apart.
    """
    out = np.empty((*img.face.shape, 3))
    out[:] = BACKGROUND
    hit = img.face >= 0
    out[hit] = face_rgb[img.face[hit]] * img.shade[hit, None]
    if face_element is not None:
        out[element_outline(img, face_element)] = (0.15, 0.15, 0.15)
    return np.clip(out, 0.0, 1.0)
