"""Refined building masks (paper section 2.5): M1 from the aligned BIM, M2 with instances, M3 with M0.

M1: the BIM mesh under a stage's BIM->SfM similarity, ray cast into each SfM view through the
photo's pixel centres (open3d ``RaycastingScene``; the rays follow the camera's lens distortion, so
masks sit on the photos as taken). M2 = M1 union every instance mask with more than
``beta`` of its pixels inside M1. M3 = M2 intersect M0. Masks are PNG, 0 or 255.

Beyond the paper, for M0 without weights (the projected building cloud, whose MVS holes cover a
quarter of the building): ``photo_consistent_masks`` keeps the M1 pixels whose BIM surface point has
the same colour in this view as in the other views that see it (median over views, z-buffered), so
occluders in front of the BIM and elements the BIM has but the site has not yet built drop out.
The priors stage then takes M3 = M2 intersect (M0 where the dense stage measured a depth, the
photo-consistent mask in M0's holes). Measured on the quick benchmark surveys at the coarse pose,
seeds 0, 1, 3: IoU with the true building labels 0.877 / 0.857 / 0.849 against 0.713 / 0.718 / 0.680
for M2 intersect M0 (photo-consistency alone 0.873 / 0.831 / 0.819).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.priors.distortion import photo_grid
from bim_align.run_folder import atomic_file


class MeshMaskRenderer:
    """Silhouettes of one triangle mesh (already in the SfM frame) in any number of views."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        v = np.ascontiguousarray(vertices, np.float32)
        f = np.ascontiguousarray(faces, np.uint32)
        if len(f) == 0:
            raise InputError("the BIM mesh has no faces: M1 cannot be rendered")
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))

    def rays(self, cam: Camera) -> np.ndarray:
        """[H,W,6] rays through the photo's pixel centres (+0.5; lens distortion removed), origins then
        unit directions."""
        o, d = cam.rays(photo_grid(cam))
        return np.concatenate([o, d], 1).astype(np.float32).reshape(cam.height, cam.width, 6)

    def hits(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(mask bool HxW, z-depth float32 HxW, inf where no hit)."""
        import open3d as o3d

        rays = self.rays(cam)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        # t is along unit directions; z-depth is t times the direction's camera-z component
        dz = (rays[..., 3:] @ cam.R.T.astype(np.float32))[..., 2]
        return hit, np.where(hit, t * dz, np.inf).astype(np.float32)

    def mask(self, cam: Camera) -> np.ndarray:
        return self.hits(cam)[0]


def photo_consistent_masks(renderer: MeshMaskRenderer, cams: list[Camera], images: list[np.ndarray],
                           tolerance: float = 0.08, blur_px: int = 5, min_views: int = 3,
                           depth_tolerance: float = 0.01) -> list[np.ndarray]:
    """Per view, the M1 pixels whose BIM surface point is photo-consistent across the views.

    ``images`` are RGB (uint8 or float in [0, 1]) on each camera's photo grid. For every pixel the
    BIM covers, its surface point is projected into every view; where that view's BIM z-buffer agrees
    (within ``depth_tolerance`` of the depth) the point is visible there and its colour is sampled from
    the image blurred by ``blur_px`` (the pose is a pixel or two off). The pixel is kept when its own
    colour is within ``tolerance`` (mean absolute RGB difference) of the median over those views, or
    when fewer than ``min_views`` see the point (nothing to compare with).
    """
    if len(cams) != len(images):
        raise ValueError("photo_consistent_masks: one image per camera")
    blurred, hits, depth, points = [], [], [], []
    for cam, img in zip(cams, images):
        im = np.asarray(img, np.float32)
        if im.max() > 1.5:
            im = im / 255.0
        if im.shape[:2] != (cam.height, cam.width):
            raise InputError(f"image {cam.name} is {im.shape[1]}x{im.shape[0]}, its camera {cam.width}x{cam.height}")
        if blur_px > 1:
            k = int(blur_px) | 1
            im = cv2.GaussianBlur(im, (k, k), 0)
        blurred.append(im)
        hit, z = renderer.hits(cam)
        rays = renderer.rays(cam)
        dz = (rays[..., 3:] @ cam.R.T.astype(np.float32))[..., 2]
        hits.append(hit)
        depth.append(z)
        points.append((rays[..., :3] + rays[..., 3:] * (z / np.where(hit, dz, 1.0))[..., None])[hit])
    out = []
    for i, cam in enumerate(cams):
        P = points[i].astype(np.float64)
        cols = np.full((len(cams), len(P), 3), np.nan, np.float32)
        for j, cj in enumerate(cams):
            uv, z = _photo_project(cj, P)
            u = np.floor(uv[:, 0]).astype(np.int64)
            v = np.floor(uv[:, 1]).astype(np.int64)
            ok = np.isfinite(uv).all(1) & (z > 0) & (u >= 0) & (u < cj.width) & (v >= 0) & (v < cj.height)
            idx = np.flatnonzero(ok)
            vis = np.abs(depth[j][v[idx], u[idx]] - z[idx]) < depth_tolerance * z[idx]
            idx = idx[vis]
            cols[j, idx] = blurred[j][v[idx], u[idx]]
        n_vis = np.isfinite(cols[..., 0]).sum(0)
        with np.errstate(all="ignore"):
            med = np.nanmedian(cols, axis=0)
        dev = np.abs(cols[i] - med).mean(1)
        keep = (n_vis < min_views) | (dev < tolerance)
        m = np.zeros((cam.height, cam.width), bool)
        m[hits[i]] = keep
        out.append(m)
    return out


def _photo_project(cam: Camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (photo pixel coordinates with pixel centres at +0.5, camera z), lens distortion applied."""
    return cam.project_photo(X)


def refine_with_instances(m1: np.ndarray, instances: list[np.ndarray], beta: float = 0.9) -> tuple[np.ndarray, int]:
    """M2 = M1 union the instances with more than ``beta`` of their pixels in M1; also the count kept."""
    m2 = m1.copy()
    kept = 0
    for inst in instances:
        n = int(inst.sum())
        if n and (m1 & inst).sum() > beta * n:
            m2 |= inst
            kept += 1
    return m2, kept


def refine_with_labels(m1: np.ndarray, labels: np.ndarray, beta: float = 0.9) -> tuple[np.ndarray, int]:
    """``refine_with_instances`` for a label map of disjoint segments (superpixels), in one pass."""
    lab = labels.ravel()
    n = np.bincount(lab)
    inside = np.bincount(lab, weights=m1.ravel().astype(np.float64), minlength=len(n))
    keep = (n > 0) & (inside > beta * n)
    return m1 | keep[labels], int(keep.sum())


def trusted_m3(m2: np.ndarray, m1: np.ndarray, m0: np.ndarray, evidence: np.ndarray, fallback: np.ndarray,
               min_agreement: float = 0.5) -> tuple[np.ndarray, dict]:
    """M3 = M2 cut by M0 only where M0 is trusted; elsewhere by ``fallback`` (all True: M2 itself).

    A view's M0 is trusted when its IoU with M1 reaches ``min_agreement`` (a view where the building
    cloud missed the building, or covers clutter, would otherwise carve M1 up); within a trusted
    view an M0 pixel counts where it has ``evidence`` (the dense stage measured a depth there), so
    MVS holes fall back. Returns (M3, {m0_m1_iou, m0_evidence: share of M1 with evidence, m0_trusted}).
    """
    agree = iou(m0, m1)
    trusted = bool(agree >= min_agreement)
    cut = np.where(evidence, m0, fallback) if trusted else fallback
    n1 = int(m1.sum())
    info = {"m0_m1_iou": round(agree, 4), "m0_evidence": round(float((evidence & m1).sum() / n1), 4) if n1 else 0.0,
            "m0_trusted": trusted}
    return m2 & cut, info


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    u = np.logical_or(a, b).sum()
    return 1.0 if u == 0 else float(np.logical_and(a, b).sum() / u)


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    with atomic_file(path) as tmp:
        if not cv2.imwrite(str(tmp), np.where(mask, 255, 0).astype(np.uint8)):
            raise OSError(f"cannot write mask {path}")


def read_mask(path: str | Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"mask {path} is missing or unreadable: rerun the priors stage")
    return m > 127
