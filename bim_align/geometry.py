"""Small geometric helpers with one definition each, at the bottom of the layers.

Every layer (io, reconstruct, priors, align, evaluate, synthetic, render) may import this module;
it imports nothing from the project but ``errors``. The Sim(3) algebra proper (compose, decompose,
camera fits) lives in ``align/sim3.py``, which re-exports ``umeyama`` from here so that
``reconstruct`` (below ``align``) can fit similarities without importing upwards.
"""

from __future__ import annotations

import numpy as np

from bim_align.errors import InputError

__all__ = ["look_at", "median_spacing", "transform_points", "umeyama"]

_Z_UP = (0.0, 0.0, 1.0)


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``x' = s R x + t`` for a 4x4 similarity ``T`` and points ``X`` [..., 3] (shape kept, float64)."""
    T = np.asarray(T, dtype=np.float64).reshape(4, 4)
    return np.asarray(X, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def look_at(centre, target, up=_Z_UP) -> np.ndarray:
    """cam_from_world 4x4 (OpenCV: x right, y down, z forward) of a camera at ``centre`` facing ``target``.

    ``up`` is the world's up direction; the camera's image y axis points away from it.
    """
    c, tg, u = (np.asarray(v, dtype=np.float64).reshape(3) for v in (centre, target, up))
    f = tg - c
    f = f / np.linalg.norm(f)
    r = np.cross(f, u)
    r = r / np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = -R @ c
    return M


def median_spacing(points: np.ndarray, sample: int = 20000, seed: int = 0) -> float:
    """Median distance of a point to its nearest neighbour, over a seeded sample of ``sample`` query points.

    The tree holds every point, so sampling only thins the queries. 0.0 for fewer than 2 points
    (callers that cannot work without a spacing check first). When most points are duplicates the
    median is 0; the mean of the non-zero distances stands in, so a spacing is never 0 for a cloud
    with two distinct points.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    q = pts if len(pts) <= sample else pts[rng.choice(len(pts), sample, replace=False)]
    d, _ = cKDTree(pts).query(q, k=2)
    s = float(np.median(d[:, 1]))
    if not s > 0:
        nz = d[:, 1][d[:, 1] > 0]
        s = float(nz.mean()) if len(nz) else 0.0
    return s


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True,
            weights: np.ndarray | None = None) -> np.ndarray:
    """Least-squares similarity ``T`` (4x4) with ``dst ~ s R src + t`` (Umeyama 1991), optionally weighted.

    Raises ``InputError`` when the points cannot determine a rotation (fewer than 3, or all on a line).
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise InputError(f"umeyama: {len(src)} source points but {len(dst)} target points; give matched pairs")
    if len(src) < 3:
        raise InputError(f"umeyama: {len(src)} point pairs; at least 3 non-collinear pairs are needed")
    w = np.ones(len(src)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    if w.shape[0] != len(src) or np.any(w < 0) or w.sum() <= 0:
        raise InputError("umeyama: weights must be non-negative, one per pair, not all zero")
    w = w / w.sum()
    mu_s = w @ src
    mu_d = w @ dst
    xs = src - mu_s
    xd = dst - mu_d
    var_s = float(w @ np.einsum("ij,ij->i", xs, xs))
    cov = (xd * w[:, None]).T @ xs  # sum_i w_i (d_i)(s_i)^T
    U, S, Vt = np.linalg.svd(cov)
    # Rank test relative to the spread itself: collinear points leave the rotation about the line free.
    if var_s <= 0 or S[1] <= 1e-12 * max(S[0], 1e-300):
        raise InputError("umeyama: the source points are coincident or collinear; the rotation is undetermined")
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T
