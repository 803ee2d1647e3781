"""Visible feature edges of a mesh seen by a camera (the line drawing of the paper's Figure 2).

A BIM drawn as all its triangles is an unreadable blur; what a site engineer compares against the
photo is its outline: feature edges (where adjacent faces meet at more than ``angle_deg``) and
boundary edges (open sheets, cut elements). Hidden lines are removed with a z-buffer: the mesh is
ray cast from the camera (open3d ``RaycastingScene``) and every edge is sampled about once per
pixel; a sample is kept when nothing in the z-buffer lies clearly in front of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from bim_align.cameras import Camera


def feature_edges(mesh: trimesh.Trimesh, angle_deg: float = 30.0) -> np.ndarray:
    """Feature and boundary edges of ``mesh`` as segments [E, 2, 3] (in the mesh's frame).

    Vertices are merged first: meshes exported per face (OBJ, PLY from IFC) would otherwise make
    every triangle edge a boundary edge.
    """
    m = mesh.copy()
    m.merge_vertices()
    if len(m.faces) == 0:
        return np.zeros((0, 2, 3))
    # Degenerate (zero-area) faces have undefined normals and would flag spurious creases.
    m.update_faces(m.nondegenerate_faces())
    adj_edges = m.face_adjacency_edges
    sharp = adj_edges[m.face_adjacency_angles > np.deg2rad(angle_deg)]
    boundary = m.edges_sorted[trimesh.grouping.group_rows(m.edges_sorted, require_count=1)]
    idx = np.unique(np.sort(np.concatenate([sharp.reshape(-1, 2), boundary.reshape(-1, 2)]), axis=1), axis=0)
    return m.vertices[idx]


class DepthBuffer:
    """Ray-cast z-buffer of one mesh (in the camera's world frame), reusable across cameras."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            np.ascontiguousarray(vertices, dtype=np.float32), np.ascontiguousarray(faces, dtype=np.uint32)
        )

    @classmethod
    def of(cls, mesh: trimesh.Trimesh) -> DepthBuffer:
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces))

    def hits(self, cam: Camera, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(z-depth [N] (``inf``: no face), unit face normals [N,3]) at pinhole pixels [N,2] of ``cam``."""
        origins, dirs = cam.rays(pixels)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        hit = self.scene.cast_rays(rays)
        t = hit["t_hit"].numpy().astype(np.float64)
        return t * (dirs @ cam.R[2]), hit["primitive_normals"].numpy().astype(np.float64)

    def zdepth(self, cam: Camera) -> np.ndarray:
        """Camera z-depth [H, W] at pixel centres (+0.5), ``inf`` where no face is hit."""
        u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
        pix = np.stack([u.ravel(), v.ravel()], axis=1)
        origins, dirs = cam.rays(pix)
        rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
        t = self.scene.cast_rays(rays)["t_hit"].numpy().astype(np.float64)
        # Range along a unit ray -> z-depth: scale by the ray's cosine to the optical axis.
        cos = dirs @ cam.R[2]
        return (t * cos).reshape(cam.height, cam.width)


@dataclass
class EdgeDrawing:
    """Visible polylines of one view, in pinhole pixel coordinates."""

    polylines: list[np.ndarray]
    """Each [M, 2] float pixels (pixel-centre convention) of one visible run of an edge."""
    n_edges: int
    """Edges in front of the camera that were tested."""
    n_samples: int
    n_visible_samples: int


def farthest_depth(zbuf: np.ndarray, window_px: int = 1) -> np.ndarray:
    """The farthest z-buffer depth [H, W] in a (2*window_px+1)^2 window (no hit: a huge depth)."""
    return cv2.dilate(
        np.where(np.isfinite(zbuf), zbuf, np.float32(3e38)).astype(np.float32),
        np.ones((2 * window_px + 1, 2 * window_px + 1), np.uint8),
    )


def unhidden(
    uv: np.ndarray, z: np.ndarray, zmax: np.ndarray, occlusion_tolerance: float = 0.01
) -> np.ndarray:
    """Edge samples (pixels [N,2], depth [N]) that no surface hides: ``z <= zmax * (1 + tolerance)``.

    ``zmax`` is ``farthest_depth`` of the same camera's z-buffer; the rule is ``visible_edges``'s.
    """
    H, W = zmax.shape
    ix = np.clip(uv[:, 0].astype(int), 0, W - 1)
    iy = np.clip(uv[:, 1].astype(int), 0, H - 1)
    return z <= zmax[iy, ix] * (1.0 + occlusion_tolerance)


def _clip_to_near(a: np.ndarray, b: np.ndarray, za: np.ndarray, zb: np.ndarray, near: np.ndarray):
    """Clip segments (camera coordinates) to z >= near; returns the kept rows and new endpoints."""
    keep = (za >= near) | (zb >= near)
    a, b, za, zb, near = a[keep], b[keep], za[keep], zb[keep], near[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.clip((near - za) / (zb - za), 0.0, 1.0)
    a2 = np.where((za < near)[:, None], a + s[:, None] * (b - a), a)
    b2 = np.where((zb < near)[:, None], a + s[:, None] * (b - a), b)
    return keep, a2, b2


def visible_edges(
    segments_world: np.ndarray,
    cam: Camera,
    zbuf: np.ndarray,
    *,
    occlusion_tolerance: float = 0.01,
    window_px: int = 1,
    samples_per_px: float = 1.0,
    min_run_px: int = 6,
) -> EdgeDrawing:
    """Hidden-line removal of segments [E,2,3] against a z-buffer [H,W] of the same camera.

    A sample at depth z is visible when ``z <= zmax * (1 + occlusion_tolerance)``, where zmax is the
    farthest z-buffer value in a (2*window_px+1)^2 window around its pixel: the edge itself lies on
    the surface, and at creases and silhouettes its own pixel may see either neighbouring face or the
    background; taking the farthest depth nearby keeps those, while a surface that covers the whole
    window in front of the edge still hides it. The tolerance is relative to depth so it holds at any
    scene scale. Runs shorter than ``min_run_px`` are dropped: a hidden edge that starts at a visible
    vertex pokes out for a few pixels within the tolerance.
    """
    H, W = zbuf.shape
    seg = np.asarray(segments_world, dtype=np.float64).reshape(-1, 2, 3)
    if len(seg) == 0:
        return EdgeDrawing([], 0, 0, 0)
    a = cam.world_to_cam(seg[:, 0])
    b = cam.world_to_cam(seg[:, 1])
    # Near plane: a small fraction of each segment's farther depth (scale-free).
    zfar = np.maximum(a[:, 2], b[:, 2])
    near = np.maximum(1e-3 * np.abs(zfar), 1e-9)
    _, a, b = _clip_to_near(a, b, a[:, 2], b[:, 2], near)
    if len(a) == 0:
        return EdgeDrawing([], 0, 0, 0)
    K = cam.K
    pa = (a @ K.T)[:, :2] / a[:, 2:3]
    pb = (b @ K.T)[:, :2] / b[:, 2:3]
    # Cull segments entirely off-screen (both ends beyond the same image side).
    off = (
        ((pa[:, 0] < 0) & (pb[:, 0] < 0))
        | ((pa[:, 0] > W) & (pb[:, 0] > W))
        | ((pa[:, 1] < 0) & (pb[:, 1] < 0))
        | ((pa[:, 1] > H) & (pb[:, 1] > H))
    )
    a, b, pa, pb = a[~off], b[~off], pa[~off], pb[~off]
    if len(a) == 0:
        return EdgeDrawing([], 0, 0, 0)
    # Clamp the image-space length used for sampling: a segment reaching far outside the frame
    # would otherwise ask for millions of samples.
    length_px = np.minimum(np.linalg.norm(pb - pa, axis=1), 4.0 * (W + H))
    n = np.maximum(2, np.ceil(length_px * samples_per_px).astype(int) + 1)
    zmax = farthest_depth(zbuf, window_px)
    polylines: list[np.ndarray] = []
    # Samples are spaced uniformly in image space; perspective-correct interpolation in camera
    # space gives each sample's true depth.
    offsets = np.concatenate([[0], np.cumsum(n)])
    total = int(offsets[-1])
    seg_id = np.repeat(np.arange(len(a)), n)
    s_img = (np.arange(total) - offsets[seg_id]) / (n[seg_id] - 1)
    za, zb = a[seg_id, 2], b[seg_id, 2]
    # Inverse depth is linear in the image-space parameter s.
    inv_z = (1 - s_img) / za + s_img / zb
    z = 1.0 / inv_z
    uv = pa[seg_id] + s_img[:, None] * (pb[seg_id] - pa[seg_id])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    vis = inside & unhidden(uv, z, zmax, occlusion_tolerance)
    n_samples = int(inside.sum())
    n_vis = int(vis.sum())
    # Split each segment's samples into runs of consecutive visible samples.
    for i in range(len(a)):
        lo, hi = offsets[i], offsets[i + 1]
        v = vis[lo:hi]
        if not v.any():
            continue
        d = np.diff(np.concatenate([[0], v.astype(np.int8), [0]]))
        starts = np.flatnonzero(d == 1)
        ends = np.flatnonzero(d == -1)
        for s0, e0 in zip(starts, ends):
            if e0 - s0 >= max(2, int(np.ceil(min_run_px * samples_per_px))):
                polylines.append(uv[lo + s0 : lo + e0])
    return EdgeDrawing(polylines, len(a), n_samples, n_vis)


def distort_pixels(uv: np.ndarray, cam: Camera) -> np.ndarray:
    """Pinhole pixels -> pixels of the camera's photo, through its lens model (any COLMAP model).

    Overlays are drawn on the original photos, which SfM models with distortion; the z-buffer and
    the hidden-line test work in the pinhole image and only the drawing is distorted.
    """
    return cam.distort(uv)


def draw_polylines(
    image: np.ndarray,
    polylines: list[np.ndarray],
    cam: Camera | None = None,
    *,
    color: tuple[int, int, int] = (255, 96, 0),
    thickness: int = 2,
) -> np.ndarray:
    """Draw antialiased polylines (pixel-centre coordinates) on a copy of a BGR/RGB uint8 image."""
    out = image.copy()
    shift = 4  # sub-pixel precision of cv2's fixed-point coordinates
    pts = []
    for pl in polylines:
        q = distort_pixels(pl, cam) if cam is not None else pl
        # a line leaving the lens model's field (NaN) is cut there, never drawn to a folded-back pixel
        ok = np.isfinite(q).all(axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(np.int8), [0]])))
        for s0, e0 in zip(edges[::2], edges[1::2]):
            if e0 - s0 >= 2:
                # cv2 puts integer coordinates at pixel centres; ours sit at +0.5.
                pts.append(np.round((q[s0:e0] - 0.5) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2))
    if pts:
        cv2.polylines(
            out, pts, isClosed=False, color=color, thickness=thickness, lineType=cv2.LINE_AA, shift=shift
        )
    return out
