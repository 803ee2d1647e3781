"""Ray-cast rendering of the site (open3d RaycastingScene): colour, class labels and z-depth.

Colour: per-class atlas albedo x per-object tint x (ambient + lambert sun with cast shadows),
supersampled s x s per pixel; the lighting is view-independent so SfM sees a consistent scene.
Labels and depth come from the single ray through each pixel centre (+0.5 convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from bim_align.synthetic.site import LABEL_NAMES, Site
from bim_align.synthetic.textures import Atlas, planar_coords, sample


@dataclass
class SceneRays:
    """The site's ray-casting scene (design frame) and per-triangle attributes."""

    scene: o3d.t.geometry.RaycastingScene
    face_normal: np.ndarray
    face_label: np.ndarray
    face_tint: np.ndarray
    n_building_faces: int


def build_scene(site: Site) -> SceneRays:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(site.vertices.astype(np.float32)),
                        o3d.core.Tensor(site.faces.astype(np.uint32)))
    v = site.vertices[site.faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return SceneRays(scene, n, site.face_label, site.face_tint, site.n_building_faces)


def cast(sr: SceneRays, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_hit [N] in units of |dir|, inf on a miss; triangle id [N], -1 on a miss)."""
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    out = sr.scene.cast_rays(o3d.core.Tensor(rays))
    t = out["t_hit"].numpy().astype(np.float64)
    pid = out["primitive_ids"].numpy().astype(np.int64)
    pid[~np.isfinite(t)] = -1
    return t, pid


def pixel_rays(K: np.ndarray, cam_from_world: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays through pixels [N,2]; directions scaled so that the hit distance is the z-depth."""
    R, tvec = cam_from_world[:3, :3], cam_from_world[:3, 3]
    C = -R.T @ tvec
    d_cam = np.concatenate([px, np.ones((len(px), 1))], axis=1) @ np.linalg.inv(K).T
    return np.broadcast_to(C, d_cam.shape), d_cam @ R


def _shade(sr: SceneRays, atlases: dict[str, Atlas], origins: np.ndarray, dirs: np.ndarray, sun: np.ndarray,
           sky: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    t, pid = cast(sr, origins, dirs)
    hit = pid >= 0
    col = np.empty((len(t), 3))
    # Sky: a vertical gradient, featureless on purpose.
    dn = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    w = np.clip(dn[:, 2:3], 0, 1)
    col[~hit] = ((1 - w) * sky[0] + w * sky[1])[~hit]
    if hit.any():
        p = origins[hit] + t[hit, None] * dirs[hit]
        n = sr.face_normal[pid[hit]]
        n = np.where((np.sum(n * dirs[hit], axis=1) > 0)[:, None], -n, n)  # face the viewer
        lab = sr.face_label[pid[hit]]
        uv = planar_coords(p, n)
        alb = np.empty((len(p), 3))
        for cid in np.unique(lab):
            m = lab == cid
            alb[m] = sample(atlases[LABEL_NAMES[int(cid)]], uv[m])
        alb *= sr.face_tint[pid[hit]]
        # Cast shadows: a second ray towards the sun, offset off the surface.
        ts, _ = cast(sr, p + 0.02 * n, np.broadcast_to(sun, p.shape))
        lit = ~np.isfinite(ts)
        lam = np.clip(n @ sun, 0, None) * lit
        col[hit] = alb * (0.38 + 0.72 * lam)[:, None]
    return col


def render_view(sr: SceneRays, atlases: dict[str, Atlas], K: np.ndarray, cam_from_world: np.ndarray,
                width: int, height: int, supersample: int, sun: np.ndarray,
                sky: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(linear colour [H,W,3] float, labels [H,W] uint8, z-depth [H,W] float32 with 0 on sky)."""
    s = supersample
    # Sub-pixel sample offsets in (0, 1): a regular s x s grid inside each pixel.
    off = (np.arange(s) + 0.5) / s
    uu, vv = np.meshgrid(np.arange(width * s) // s + np.tile(off, width),
                         np.arange(height * s) // s + np.tile(off, height))
    o, d = pixel_rays(K, cam_from_world, np.stack([uu.ravel(), vv.ravel()], 1))
    col = _shade(sr, atlases, o, d, sun, sky).reshape(height, s, width, s, 3).mean(axis=(1, 3))

    uc, vc = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    o, d = pixel_rays(K, cam_from_world, np.stack([uc.ravel(), vc.ravel()], 1))
    t, pid = cast(sr, o, d)
    lab = np.zeros(len(t), np.uint8)
    lab[pid >= 0] = sr.face_label[pid[pid >= 0]]
    depth = np.where(pid >= 0, t, 0.0).astype(np.float32)
    return col, lab.reshape(height, width), depth.reshape(height, width)
