"""Refined building masks (paper section 2.5): M1 from the aligned BIM, M2 with instances, M3 with M0.

M1: the BIM mesh under a stage's BIM->SfM similarity, ray cast into each SfM view through the
photo's pixel centres (open3d ``RaycastingScene``; the rays follow the camera's lens distortion, so
masks sit on the photos as taken). M2 = M1 union every instance mask with more than
``beta`` of its pixels inside M1. M3 = M2 intersect M0. Masks are PNG, 0 or 255.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.priors.distortion import photo_grid
from bim_align.run_folder import atomic_file


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """x' = s R x + t for a 4x4 similarity."""
    T = np.asarray(T, np.float64)
    return np.asarray(X, np.float64) @ T[:3, :3].T + T[:3, 3]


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
