"""Small geometric helpers with one definition each, at the bottom of the layers.

Every layer (io, reconstruct, priors, align, evaluate, synthetic, render) may import this module;
it imports nothing from the project but ``errors``. The Sim(3) algebra proper (compose, decompose,
differences) lives in ``align/sim3.py``, which re-exports ``umeyama``, ``project_to_so3``, ``sim3_matrix``
and ``fit_sim3_cameras`` from here so that ``reconstruct`` (below ``align``) can fit similarities, from
points or from cameras, without importing upwards.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol

import numpy as np

from bim_align.errors import InputError

__all__ = [
    "fit_sim3_cameras",
    "look_at",
    "median_spacing",
    "project_to_so3",
    "ransac_plane",
    "sim3_matrix",
    "transform_points",
    "umeyama",
]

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


def ransac_plane(
    points: np.ndarray,
    distance: float,
    iterations: int,
    seed: int = 0,
    score_sample: int = 20_000,
) -> tuple[np.ndarray, np.ndarray]:
    """The plane within ``distance`` of the most ``points``: seeded RANSAC over minimal triples.

    Returns (plane ``[a, b, c, d]`` with a unit normal, ``a x + b y + c z + d = 0``; the indices of the
    points within ``distance`` of it, ascending). Each of ``iterations`` triples is scored by its inliers
    among a seeded sample of at most ``score_sample`` points (ties: the earlier triple); the best is refitted
    by least squares to its inliers among all points, and again to the points within ``distance`` of the
    refit, while that gains inliers (at most 3 times). All ``iterations`` are drawn (no early stop; 0.3-0.5 s
    for 1000 on a 50,000-point cloud). The same points and seed give the same plane on every run and machine:
    open3d's ``segment_plane`` does not (its threads race, and between two near-equal planes the winner
    changes run to run, seed or not).
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) < 3:
        raise ValueError(f"a plane needs at least 3 points, got {len(P)}")
    if not distance > 0 or iterations < 1:
        raise ValueError(f"distance must be > 0 and iterations >= 1 (got {distance}, {iterations})")
    rng = np.random.default_rng(seed)
    S = P if len(P) <= score_sample else P[np.sort(rng.choice(len(P), score_sample, replace=False))]
    tri = P[rng.integers(0, len(P), size=(iterations, 3))]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > 1e-12 * max(float(np.ptp(P, axis=0).max()), 1e-12) ** 2
    counts = np.full(iterations, -1, dtype=np.int64)
    n[ok] /= norm[ok, None]
    d = -np.einsum("ij,ij->i", n, tri[:, 0])
    for lo in range(0, iterations, 64):
        sl = np.arange(lo, min(lo + 64, iterations))
        sl = sl[ok[sl]]
        if len(sl):
            counts[sl] = (np.abs(S @ n[sl].T + d[sl]) < distance).sum(axis=0)
    best = int(np.argmax(counts))  # the first of the largest
    if counts[best] < 0:
        raise ValueError(f"no plane: the {len(P)} points are (nearly) coincident or collinear")
    plane = np.append(n[best], d[best])
    inl = np.flatnonzero(np.abs(P @ plane[:3] + plane[3]) < distance)
    for _ in range(3):
        if len(inl) < 3:
            break
        c = P[inl].mean(axis=0)
        normal = np.linalg.svd(P[inl] - c, full_matrices=False)[2][2]
        if normal @ plane[:3] < 0:
            normal = -normal
        refit = np.append(normal, -normal @ c)
        inl_refit = np.flatnonzero(np.abs(P @ refit[:3] + refit[3]) < distance)
        if len(inl_refit) < len(inl):
            break
        gained = len(inl_refit) > len(inl)
        plane, inl = refit, inl_refit
        if not gained:
            break
    return plane, inl


def umeyama(
    src: np.ndarray, dst: np.ndarray, with_scale: bool = True, weights: np.ndarray | None = None
) -> np.ndarray:
    """Least-squares similarity ``T`` (4x4) with ``dst ~ s R src + t`` (Umeyama 1991), optionally weighted.

    Raises ``InputError`` when the points cannot determine a rotation (fewer than 3, or all on a line).
    """
    src = np.asarray(src, dtype=np.float64).reshape(-1, 3)
    dst = np.asarray(dst, dtype=np.float64).reshape(-1, 3)
    if src.shape != dst.shape:
        raise InputError(
            f"umeyama: {len(src)} source points but {len(dst)} target points; give matched pairs"
        )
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
        raise InputError(
            "umeyama: the source points are coincident or collinear; the rotation is undetermined"
        )
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1.0
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / var_s) if with_scale else 1.0
    T = np.eye(4)
    T[:3, :3] = s * R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T


def sim3_matrix(s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 matrix of ``x' = s R x + t``."""
    T = np.eye(4)
    T[:3, :3] = float(s) * np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def project_to_so3(M: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to a 3x3 matrix."""
    U, _, Vt = np.linalg.svd(np.asarray(M, dtype=np.float64).reshape(3, 3))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


class PosedCamera(Protocol):
    """What a camera fit reads of a camera (``bim_align.cameras.Camera`` is one)."""

    @property
    def R(self) -> np.ndarray: ...  # world -> camera rotation; its rows are the camera axes in the world

    @property
    def center(self) -> np.ndarray: ...


def _scale(T: np.ndarray) -> float:
    return float(np.cbrt(np.linalg.det(T[:3, :3])))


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


def fit_sim3_cameras(
    cams_src: Mapping[str, PosedCamera],
    cams_dst: Mapping[str, PosedCamera],
    axis_length: float | None = None,
    outlier_factor: float = 4.0,
) -> np.ndarray:
    """Similarity mapping the src world frame onto the dst world frame from the cameras both contain.

    Uses centres and orientations jointly: each camera contributes its centre and three points at
    ``axis_length`` along its axes (default: the typical distance from the cameras to the point
    their optical axes converge on, or the centres' spread when they do not converge; in the dst
    frame that length is multiplied by the scale found so far). The initial guess is the chordal mean
    of the per-camera rotations plus a closed-form scale/shift from centres, so a single straight flight
    line still works. Cameras whose residual exceeds ``outlier_factor`` times the median are dropped once
    and the fit redone (an SfM model can hold a few badly posed images).
    """
    names = sorted(set(cams_src) & set(cams_dst))
    if len(names) < 2:
        raise InputError(
            f"fit_sim3_cameras: {len(names)} cameras in common; at least 2 are needed "
            "(check that both sets use the same image names)"
        )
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
        raise InputError(
            "fit_sim3_cameras: the destination cameras share one centre; the scale is undetermined"
        )
    t = np.median(cd - s * cs @ R.T, axis=0)
    T = sim3_matrix(s, R, t)
    d = _scene_depth(Rs, cs, spread) if axis_length is None else float(axis_length)

    def residuals(T: np.ndarray) -> np.ndarray:
        sc = _scale(T)
        return np.array(
            [
                np.linalg.norm(
                    transform_points(T, _axis_points(Rs[i], cs[i], d)) - _axis_points(Rd[i], cd[i], sc * d),
                    axis=1,
                ).mean()
                for i in range(len(names))
            ]
        )

    keep = np.ones(len(names), dtype=bool)
    for _ in range(5):
        res = residuals(T)
        new_keep = res <= outlier_factor * max(float(np.median(res)), 1e-9 * s * d)
        if new_keep.sum() < 2:
            new_keep = keep
        src = np.vstack([_axis_points(Rs[i], cs[i], d) for i in np.flatnonzero(new_keep)])
        dst = np.vstack([_axis_points(Rd[i], cd[i], s * d) for i in np.flatnonzero(new_keep)])
        T_new = umeyama(src, dst, with_scale=True)
        s_new = _scale(T_new)
        done = np.array_equal(new_keep, keep) and abs(s_new / s - 1) < 1e-9
        T, s, keep = T_new, s_new, new_keep
        if done:
            break
    return T


def camera_up(rotations: np.ndarray) -> np.ndarray:
    """Mean world direction of the cameras' image 'up' (-y axis; ``rotations`` [N,3,3] world -> camera);
    horizontal parts cancel around a site, but it leans with the cameras' pitch."""
    up = -np.asarray(rotations, np.float64).reshape(-1, 3, 3)[:, 1, :].mean(0)
    n = np.linalg.norm(up)
    return up / n if n > 0 else np.array([0.0, 0.0, 1.0])


def level_horizon_up(rotations: np.ndarray, min_spread: float = 0.05) -> np.ndarray | None:
    """Gravity from level photos: every camera's image-right axis is horizontal, so up is the direction
    most perpendicular to all of them. Unlike the mean image-up it does not lean with the cameras' pitch
    when they do not surround the building (a facade survey); None when the image-right axes do not
    spread over enough yaw to fix it. The sign is not fixed."""
    X = np.asarray(rotations, np.float64).reshape(-1, 3, 3)[:, 0, :]
    w, V = np.linalg.eigh(X.T @ X / len(X))
    if w[1] < min_spread or w[0] > 0.2 * w[1]:
        return None
    return V[:, 0]


def camera_gravity(
    rotations: np.ndarray, min_consistency: float = 0.5
) -> tuple[np.ndarray | None, str, float | None]:
    """The cameras' gravity: (unit up or None, how it was found, the image-up consistency in [0, 1]).

    Level horizons when the image-right axes spread, signed by the mean image-up; else the mean image-up
    itself; None when the cameras' image-up directions do not agree (``min_consistency``)."""
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    if not len(R):
        return None, "no cameras", None
    consistency = float(np.linalg.norm(R[:, 1, :].mean(0)))
    if consistency < min_consistency:
        return None, "the cameras' image-up directions do not agree", consistency
    mean_up = camera_up(R)
    level = level_horizon_up(R)
    if level is None:
        return mean_up, "mean image-up", consistency
    return (level if level @ mean_up > 0 else -level), "level horizons", consistency
