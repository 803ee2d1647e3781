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
    face_material: np.ndarray
    """[F] texture atlas id per triangle."""
    material_names: dict[int, str]
    """Atlas name by material id."""


def build_scene(site: Site) -> SceneRays:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(site.vertices.astype(np.float32)), o3d.core.Tensor(site.faces.astype(np.uint32))
    )
    v = site.vertices[site.faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    # float32 attributes: shading hundreds of thousands of samples per view is memory-bound.
    material = site.face_label if site.face_material is None else site.face_material
    names = LABEL_NAMES if site.material_names is None else site.material_names
    return SceneRays(
        scene,
        n.astype(np.float32),
        site.face_label,
        site.face_tint.astype(np.float32),
        site.n_building_faces,
        material,
        names,
    )


def cast(sr: SceneRays, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(t_hit [N] in units of |dir|, inf on a miss; triangle id [N], -1 on a miss)."""
    rays = np.empty((len(dirs), 6), np.float32)
    rays[:, :3] = origins
    rays[:, 3:] = dirs
    out = sr.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
    t = out["t_hit"].numpy()
    pid = out["primitive_ids"].numpy().astype(np.int64)
    pid[~np.isfinite(t)] = -1
    return t.astype(np.float64), pid


def pixel_rays(K: np.ndarray, cam_from_world: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centre [3], directions [N,3]) through pixels [N,2], scaled so the hit distance is the z-depth.

    Written elementwise: small-matrix products through BLAS were the slowest part on a busy machine.
    """
    R, tvec = cam_from_world[:3, :3], cam_from_world[:3, 3]
    C = -R.T @ tvec
    x = (px[:, 0] - K[0, 2] - K[0, 1] * (px[:, 1] - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (px[:, 1] - K[1, 2]) / K[1, 1]
    d = x[:, None] * R[0] + y[:, None] * R[1] + R[2]
    return C, d


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[:, 0] * b[..., 0] + a[:, 1] * b[..., 1] + a[:, 2] * b[..., 2]


def _shade(
    sr: SceneRays,
    atlases: dict[str, Atlas],
    C: np.ndarray,
    dirs: np.ndarray,
    sun: np.ndarray,
    sky: tuple[np.ndarray, np.ndarray],
) -> np.ndarray:
    t, pid = cast(sr, C, dirs)
    dirs = dirs.astype(np.float32)
    t = t.astype(np.float32)
    hit = pid >= 0
    col = np.empty((len(t), 3), np.float32)
    # Sky: a vertical gradient, featureless on purpose.
    miss = ~hit
    dm = dirs[miss]
    w = np.clip(dm[:, 2] / np.sqrt(_dot(dm, dm)), 0, 1)[:, None]
    col[miss] = (1 - w) * sky[0].astype(np.float32) + w * sky[1].astype(np.float32)
    if hit.any():
        dh = dirs[hit]
        p = C.astype(np.float32) + t[hit, None] * dh
        ph = pid[hit]
        n = sr.face_normal[ph]
        n = np.where((_dot(n, dh) > 0)[:, None], -n, n)  # face the viewer
        mat = sr.face_material[ph]
        uv = planar_coords(p, n)
        alb = np.empty((len(p), 3), np.float32)
        for cid in np.unique(mat):
            m = mat == cid
            alb[m] = sample(atlases[sr.material_names[int(cid)]], uv[m])
        alb *= sr.face_tint[ph]
        # Cast shadows: a second ray towards the sun, offset off the surface.
        ts, _ = cast(sr, p + np.float32(0.02) * n, np.broadcast_to(sun, p.shape))
        lam = np.clip(_dot(n, sun.astype(np.float32)), 0, None) * ~np.isfinite(ts)
        col[hit] = alb * (np.float32(0.38) + np.float32(0.72) * lam)[:, None]
    return col


def render_view(
    sr: SceneRays,
    atlases: dict[str, Atlas],
    K: np.ndarray,
    cam_from_world: np.ndarray,
    width: int,
    height: int,
    supersample: int,
    sun: np.ndarray,
    sky: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(linear colour [H,W,3] float, labels [H,W] uint8, z-depth [H,W] float32 with 0 on sky)."""
    s = supersample
    # Sub-pixel sample offsets in (0, 1): a regular s x s grid inside each pixel.
    off = (np.arange(s) + 0.5) / s
    uu, vv = np.meshgrid(
        np.arange(width * s) // s + np.tile(off, width), np.arange(height * s) // s + np.tile(off, height)
    )
    C, d = pixel_rays(K, cam_from_world, np.stack([uu.ravel(), vv.ravel()], 1))
    col = _shade(sr, atlases, C, d, sun, sky).reshape(height, s, width, s, 3).mean(axis=(1, 3))

    uc, vc = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    C, d = pixel_rays(K, cam_from_world, np.stack([uc.ravel(), vc.ravel()], 1))
    t, pid = cast(sr, C, d)
    lab = np.zeros(len(t), np.uint8)
    lab[pid >= 0] = sr.face_label[pid[pid >= 0]]
    depth = np.where(pid >= 0, t, 0.0).astype(np.float32)
    return col, lab.reshape(height, width), depth.reshape(height, width)
