"""Sim(3) helpers on 4x4 numpy matrices: ``x' = s R x + t``.

Every alignment in the project is one of these (BIM -> SfM, SfM -> world, ...). The matrix form
is ``[[s R, t], [0, 0, 0, 1]]``; ``decompose_sim3`` recovers ``(s, R, t)`` with ``s > 0`` and
``det R = +1``.

``umeyama`` (our own closed-form least-squares similarity, Umeyama 1991; a test cross-checks it
against ``pycolmap.estimate_sim3d``) and ``apply`` are ``bim_align.geometry``'s, re-exported here
so that the layers below ``align`` share them. ``fit_sim3_cameras`` aligns two sets of the same
cameras (e.g. an SfM model and ground truth) from their centres *and* orientations: centres alone are
ill-conditioned on shallow arcs (FIELD-NOTES), so each camera also contributes points along its
three axes at a distance relative to the scene's size, and the fit is one Umeyama over all of them.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from bim_align.errors import InputError
from bim_align.geometry import transform_points as apply  # one definition, re-exported under its Sim(3) name
from bim_align.geometry import umeyama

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


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of ``x' = s R x + t``."""
    T = np.eye(4)
    T[:3, :3] = float(s) * np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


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


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64).reshape(3, 3))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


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
    return {"rotation_deg": rotation_angle_deg(R1, R2), "scale_ratio": s1 / s2,
            "translation": float(np.linalg.norm(t1 - t2))}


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


def _axis_points(R_cw: np.ndarray, c: np.ndarray, d: float) -> np.ndarray:
    """The centre plus points at distance ``d`` along the camera's x, y and z axes (world frame)."""
    return np.vstack([c, c + d * R_cw])  # rows of R_cw are the camera axes in world coordinates


def _scene_depth(R_cw: np.ndarray, centres: np.ndarray, spread: float) -> float:
    """Typical camera-to-scene distance: to the point nearest all optical axes (a survey's target).

    Orientation errors matter at the depth of the scene (an angle times the distance is what a
    pixel sees), so the axis points are placed there. Near-parallel axes (a nadir or straight
    strip) leave that point undetermined: then the centres' own spread is used.
    """
    z = R_cw[:, 2, :]  # optical axes in world coordinates
    P = np.eye(3)[None] - z[:, :, None] * z[:, None, :]
    A = P.sum(0)
    b = np.einsum("nij,nj->i", P, centres)
    w = np.linalg.eigvalsh(A)
    if w[0] < 1e-3 * len(z):  # axes within about 2 degrees of each other: no usable intersection
        return spread
    target = np.linalg.solve(A, b)
    depth = np.linalg.norm(centres - target, axis=1)
    ahead = np.einsum("ni,ni->n", target - centres, z) > 0
    if ahead.mean() < 0.5:
        return spread
    return float(np.clip(np.median(depth[ahead]), spread, 100.0 * spread))


def fit_sim3_cameras(cams_src: Mapping[str, Camera], cams_dst: Mapping[str, Camera],
                     axis_length: float | None = None, outlier_factor: float = 4.0) -> np.ndarray:
    """Similarity mapping the src world frame onto the dst world frame from the cameras both contain.

    Uses centres and orientations jointly: each camera contributes its centre and three points at
    ``axis_length`` along its axes (default: the typical distance from the cameras to the point
    their optical axes converge on, or the centres' spread when they do not converge; in the dst
    frame that length is multiplied by the scale found so far). The initial guess is the chordal mean of the per-camera rotations plus a
    closed-form scale/shift from centres, so a single straight flight line still works. Cameras
    whose residual exceeds ``outlier_factor`` times the median are dropped once and the fit redone
    (an SfM model can hold a few badly posed images).
    """
    names = sorted(set(cams_src) & set(cams_dst))
    if len(names) < 2:
        raise InputError(f"fit_sim3_cameras: {len(names)} cameras in common; at least 2 are needed "
                         "(check that both sets use the same image names)")
    Rs = np.stack([cams_src[n].R for n in names])
    Rd = np.stack([cams_dst[n].R for n in names])
    cs = np.stack([cams_src[n].center for n in names])
    cd = np.stack([cams_dst[n].center for n in names])

    # Rotation: R_dst_cw = R_src_cw R^T for every camera, so R ~ R_d^T R_s; chordal average.
    R = project_to_so3(np.einsum("nji,njk->ik", Rd, Rs))
    cs0 = cs - cs.mean(0)
    spread = float(np.median(np.linalg.norm(cs0, axis=1)))
    if spread <= 0:
        raise InputError("fit_sim3_cameras: the source cameras share one centre; the scale is undetermined")
    # Robust start (a few badly posed cameras must not steer it): scale as the median ratio of
    # pairwise centre distances, shift as the per-axis median.
    iu = np.triu_indices(len(names), 1)
    ds = np.linalg.norm(cs[:, None] - cs[None], axis=-1)[iu]
    dd = np.linalg.norm(cd[:, None] - cd[None], axis=-1)[iu]
    ok = ds > 1e-9 * spread
    s = float(np.median(dd[ok] / ds[ok]))
    if not np.isfinite(s) or s <= 0:
        raise InputError("fit_sim3_cameras: the destination cameras share one centre; the scale is undetermined")
    t = np.median(cd - s * cs @ R.T, axis=0)
    T = sim3_matrix(s, R, t)
    d = _scene_depth(Rs, cs, spread) if axis_length is None else float(axis_length)

    def residuals(T: np.ndarray) -> np.ndarray:
        sc = decompose_sim3(T)[0]
        return np.array([np.linalg.norm(apply(T, _axis_points(Rs[i], cs[i], d))
                                        - _axis_points(Rd[i], cd[i], sc * d), axis=1).mean()
                         for i in range(len(names))])

    keep = np.ones(len(names), dtype=bool)
    for _ in range(5):
        res = residuals(T)
        new_keep = res <= outlier_factor * max(float(np.median(res)), 1e-9 * s * d)
        if new_keep.sum() < 2:
            new_keep = keep
        src = np.vstack([_axis_points(Rs[i], cs[i], d) for i in np.flatnonzero(new_keep)])
        dst = np.vstack([_axis_points(Rd[i], cd[i], s * d) for i in np.flatnonzero(new_keep)])
        T_new = umeyama(src, dst, with_scale=True)
        s_new = decompose_sim3(T_new)[0]
        done = np.array_equal(new_keep, keep) and abs(s_new / s - 1) < 1e-9
        T, s, keep = T_new, s_new, new_keep
        if done:
            break
    return T
