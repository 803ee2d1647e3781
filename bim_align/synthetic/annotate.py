"""Ground-truth annotations: visible BIM corner features per image and 3D pairs.

A correspondence's pixel is the exact projection of its BIM point through ``bim_to_world`` and the
true camera, so a perfect alignment scores zero. It is kept only if it is really visible in the
photo: the ray through the pixel (clutter included) must hit the as-built building near the point,
and a ring of neighbouring pixels must also land on the building at a similar depth, which keeps
annotations off silhouettes, where back-projected 3D errors explode (FIELD-NOTES).
"""

from __future__ import annotations

import numpy as np

from bim_align.synthetic.raycast import SceneRays, cast, pixel_rays


def farthest_point_order(rng: np.random.Generator, X: np.ndarray, k: int) -> np.ndarray:
    """Indices of up to k well-spread rows of X (greedy farthest-point sampling, seeded start)."""
    if len(X) == 0:
        return np.zeros(0, dtype=np.int64)
    k = min(k, len(X))
    sel = [int(rng.integers(len(X)))]
    d = np.linalg.norm(X - X[sel[0]], axis=1)
    for _ in range(k - 1):
        j = int(np.argmax(d))
        sel.append(j)
        d = np.minimum(d, np.linalg.norm(X - X[j], axis=1))
    return np.array(sel, dtype=np.int64)


def visible_features(
    sr: SceneRays,
    K: np.ndarray,
    cam_from_design: np.ndarray,
    labels: np.ndarray,
    depth: np.ndarray,
    X_design: np.ndarray,
    hit_tol_m: float,
    disc_px: float,
    disc_depth_rel: float,
    building_id: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(mask of visible, non-silhouette points [N], their pixels [N,2]) for one camera.

    ``labels``/``depth`` are the camera's pixel-centre class and z-depth maps: every pixel centre
    within ``disc_px`` of the feature must show the building within ``disc_depth_rel`` of its depth.
    """
    height, width = labels.shape
    Xc = X_design @ cam_from_design[:3, :3].T + cam_from_design[:3, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc @ K.T)[:, :2] / z[:, None]
    m = (
        (z > 0)
        & (uv[:, 0] >= disc_px + 1)
        & (uv[:, 0] <= width - disc_px - 1)
        & (uv[:, 1] >= disc_px + 1)
        & (uv[:, 1] <= height - disc_px - 1)
    )
    ok = np.zeros(len(X_design), dtype=bool)
    idx = np.flatnonzero(m)
    if len(idx) == 0:
        return ok, uv
    o, d = pixel_rays(K, cam_from_design, uv[idx])
    t, pid = cast(sr, o, d)  # t is the z-depth (d has unit z in the camera)
    good = (pid >= 0) & (pid < sr.n_building_faces) & (np.abs(t - z[idx]) < hit_tol_m)
    r = int(np.ceil(disc_px)) + 1
    for n, i in enumerate(idx):
        if not good[n]:
            continue
        u0, v0 = uv[i]
        cu, cv = int(np.floor(u0)), int(np.floor(v0))
        us = np.arange(cu - r, cu + r + 1)
        vs = np.arange(cv - r, cv + r + 1)
        U, V = np.meshgrid(us, vs)
        inside = (U + 0.5 - u0) ** 2 + (V + 0.5 - v0) ** 2 <= disc_px**2
        U, V = U[inside], V[inside]
        lab, dep = labels[V, U], depth[V, U]
        good[n] = bool(np.all(lab == building_id) and np.all(np.abs(dep - z[i]) < disc_depth_rel * z[i]))
    ok[idx[good]] = True
    return ok, uv
