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


def visible_features(sr: SceneRays, K: np.ndarray, cam_from_design: np.ndarray, width: int, height: int,
                     X_design: np.ndarray, hit_tol_m: float, ring_px: float, ring_depth_rel: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """(mask of visible, non-silhouette points [N], their pixels [N,2]) for one camera."""
    Xc = X_design @ cam_from_design[:3, :3].T + cam_from_design[:3, 3]
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (Xc @ K.T)[:, :2] / z[:, None]
    m = (z > 0) & (uv[:, 0] >= ring_px + 1) & (uv[:, 0] <= width - ring_px - 1) \
        & (uv[:, 1] >= ring_px + 1) & (uv[:, 1] <= height - ring_px - 1)
    ok = np.zeros(len(X_design), dtype=bool)
    idx = np.flatnonzero(m)
    if len(idx) == 0:
        return ok, uv
    o, d = pixel_rays(K, cam_from_design, uv[idx])
    t, pid = cast(sr, o, d)  # t is the z-depth (d has unit z in the camera)
    good = (pid >= 0) & (pid < sr.n_building_faces) & (np.abs(t - z[idx]) < hit_tol_m)
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    ring = ring_px * np.stack([np.cos(ang), np.sin(ang)], 1)
    P = (uv[idx][:, None, :] + ring[None]).reshape(-1, 2)
    o, d = pixel_rays(K, cam_from_design, P)
    tr, pr = cast(sr, o, d)
    tr, pr = tr.reshape(len(idx), 8), pr.reshape(len(idx), 8)
    on_building = (pr >= 0) & (pr < sr.n_building_faces)
    near = np.abs(tr - z[idx, None]) < ring_depth_rel * z[idx, None]
    good &= np.all(on_building & near, axis=1)
    ok[idx[good]] = True
    return ok, uv
