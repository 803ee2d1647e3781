"""Sim(3) helpers on 4x4 numpy matrices: ``x' = s R x + t``.

Every alignment in the project is one of these (BIM -> SfM, SfM -> world, ...). The matrix form
is ``[[s R, t], [0, 0, 0, 1]]``; ``decompose_sim3`` recovers ``(s, R, t)`` with ``s > 0`` and
``det R = +1``.

``umeyama`` (our own closed-form least-squares similarity, Umeyama 1991; a test cross-checks it
against ``pycolmap.estimate_sim3d``), ``apply``, ``sim3_matrix``, ``project_to_so3`` and
``fit_sim3_cameras`` are ``bim_align.geometry``'s, re-exported here so that the layers below ``align``
share them (one definition each). ``fit_sim3_cameras`` aligns two sets of the same
cameras (e.g. an SfM model and ground truth) from their centres *and* orientations: centres alone are
ill-conditioned on shallow arcs (FIELD-NOTES), so each camera also contributes points along its
three axes at a distance relative to the scene's size, and the fit is one Umeyama over all of them.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from bim_align.geometry import fit_sim3_cameras, project_to_so3, sim3_matrix, umeyama
from bim_align.geometry import transform_points as apply  # one definition, re-exported under its Sim(3) name

if TYPE_CHECKING:
    from bim_align.cameras import Camera

__all__ = [
    "apply",
    "apply_rotation",
    "compose",
    "decompose_sim3",
    "fit_sim3_cameras",
    "invert_sim3",
    "project_to_so3",
    "rotation_angle_deg",
    "sim3_difference",
    "sim3_matrix",
    "transform_camera",
    "umeyama",
]


def perturbation(deg: float, ds: float, dt: float, centre: np.ndarray, seed: int = 1) -> np.ndarray:
    """A seeded similarity of known size about ``centre``: rotation by ``deg`` degrees about a random
    axis, scale ``1 + ds``, and ``centre`` moved by ``dt`` in a random direction (tests, benchmarks)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    R = Rotation.from_rotvec(np.radians(deg) * ax).as_matrix()
    tv = rng.normal(size=3)
    tv *= dt / np.linalg.norm(tv)
    s = 1 + ds
    centre = np.asarray(centre, dtype=np.float64).reshape(3)
    return sim3_matrix(s, R, centre + tv - s * R @ centre)


def decompose_sim3(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` of a 4x4 similarity. ``R`` is re-orthonormalised so rounding never leaks in."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    A = T[:3, :3]
    det = np.linalg.det(A)
    if not np.isfinite(det) or det <= 0:
        raise ValueError(f"not a proper similarity (det of the 3x3 block is {det:.3g})")
    s = float(np.cbrt(det))
    return s, project_to_so3(A / s), T[:3, 3].copy()


def invert_sim3(T: np.ndarray) -> np.ndarray:
    """Inverse similarity: ``x = (1/s) R^T (x' - t)``."""
    s, R, t = decompose_sim3(T)
    return sim3_matrix(1.0 / s, R.T, -(R.T @ t) / s)


def compose(*Ts: np.ndarray) -> np.ndarray:
    """``compose(A, B, C) = A @ B @ C``: C applied first."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=np.float64).reshape(4, 4)
    return out


def apply_rotation(T: np.ndarray, V: np.ndarray) -> np.ndarray:
    """Rotate direction vectors (normals) ``[N,3]`` by the rotation of ``T`` (no scale, no shift)."""
    _, R, _ = decompose_sim3(T)
    return np.asarray(V, dtype=np.float64) @ R.T


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray | None = None) -> float:
    """Geodesic angle between two rotations in degrees (of ``R1`` alone when ``R2`` is None).

    Accepts 4x4 similarities too (their rotation part is used).
    """

    def rot(M: np.ndarray) -> np.ndarray:
        M = np.asarray(M, dtype=np.float64)
        return decompose_sim3(M)[1] if M.shape == (4, 4) else project_to_so3(M)

    Rd = rot(R1) if R2 is None else rot(R1) @ rot(R2).T
    c = (np.trace(Rd) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def sim3_difference(T_est: np.ndarray, T_ref: np.ndarray) -> dict[str, float]:
    """How far ``T_est`` is from ``T_ref``: rotation angle (deg), scale ratio and translation offset."""
    s1, R1, t1 = decompose_sim3(T_est)
    s2, R2, t2 = decompose_sim3(T_ref)
    return {
        "rotation_deg": rotation_angle_deg(R1, R2),
        "scale_ratio": s1 / s2,
        "translation": float(np.linalg.norm(t1 - t2)),
    }


def transform_camera(cam: Camera, T: np.ndarray) -> Camera:
    """The same camera expressed in the frame ``x' = T x`` (intrinsics unchanged).

    With ``T = s R t``: ``R'_cw = R_cw R^T``, centre ``c' = s R c + t``; the camera stays rigid, so
    its translation is in the new frame's units.
    """
    from bim_align.cameras import Camera

    s, R, t = decompose_sim3(T)
    Rc = cam.R @ R.T
    c_new = s * R @ cam.center + t
    M = np.eye(4)
    M[:3, :3] = Rc
    M[:3, 3] = -Rc @ c_new
    return Camera(cam.name, cam.K.copy(), M, cam.width, cam.height, cam.model, list(cam.params))
