"""Training views of the 3DGS stages: reading photos, masks and inverse depth, and the view bank.

Moved out of ``refine.py`` and ``trainer.py`` so that one module owns how views are held in memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from bim_align.cameras import Camera
from bim_align.errors import InputError


@dataclass
class TrainView:
    """One training view at full resolution."""

    camera: Camera
    image: np.ndarray
    """[H,W,3] float32 in [0,1]."""
    mask: np.ndarray | None = None
    """[H,W] float32 in [0,1] (1 = building), or None for no mask."""
    inv_depth: np.ndarray | None = None
    """[H,W] float32 target inverse depth, 0 where invalid."""


def _resize_weighted(a: np.ndarray, w: int, h: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Area-resize; with ``valid`` average only valid values (invalid stays 0)."""
    if valid is None:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
    num = cv2.resize((a * valid).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    out = np.where(den > 0.5, num / np.maximum(den, 1e-6), 0.0)
    return out.astype(np.float32)


class ViewBank:
    """The training views as stacked tensors per render scale (built once per scale)."""

    def __init__(self, views: list[TrainView], device: torch.device | str = "cpu"):
        if not views:
            raise InputError("no training views: the reconstruction has no registered image that is also in the survey")
        self.views = views
        self.device = torch.device(device)
        self._cache: dict[float, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self.views)

    @property
    def has_mask(self) -> bool:
        return all(v.mask is not None for v in self.views)

    @property
    def has_depth(self) -> bool:
        return any(v.inv_depth is not None for v in self.views)

    def at(self, scale: float) -> dict[str, Any]:
        key = round(float(scale), 6)
        if key in self._cache:
            return self._cache[key]
        cams, imgs, masks, depths, Ks, vms = [], [], [], [], [], []
        for v in self.views:
            W, H = v.camera.width, v.camera.height
            w, h = max(8, round(W * scale)), max(8, round(H * scale))
            cam = v.camera.scaled(w / W)
            cam = Camera(cam.name, cam.K, cam.cam_from_world, w, h, cam.model, cam.params)
            cam.K[1, :] *= (h / H) / (w / W)  # keep exact per-axis ratios when rounding differs
            cams.append(cam)
            img = v.image if v.image.shape[:2] == (h, w) else cv2.resize(v.image, (w, h), interpolation=cv2.INTER_AREA)
            imgs.append(np.asarray(img, dtype=np.float32))
            m = np.ones((h, w), np.float32) if v.mask is None else _resize_weighted(v.mask.astype(np.float32), w, h)
            masks.append(m)
            if v.inv_depth is None:
                depths.append(np.zeros((h, w), np.float32))
            else:
                d = v.inv_depth.astype(np.float32)
                depths.append(_resize_weighted(d, w, h, (d > 0).astype(np.float32)))
            Ks.append(cam.K)
            vms.append(cam.cam_from_world)
        dev = self.device
        invd = torch.as_tensor(np.stack(depths), device=dev)
        med = []
        for d in depths:
            pos = d[d > 0]
            med.append(float(np.median(pos)) if pos.size else 1.0)
        entry = {
            "cameras": cams, "width": cams[0].width, "height": cams[0].height,
            "images": torch.as_tensor(np.stack(imgs), device=dev),
            "masks": torch.as_tensor(np.stack(masks), device=dev),
            "inv_depth": invd, "depth_median": torch.as_tensor(med, dtype=torch.float32, device=dev),
            "Ks": torch.as_tensor(np.stack(Ks), dtype=torch.float32, device=dev),
            "viewmats": torch.as_tensor(np.stack(vms), dtype=torch.float32, device=dev),
        }
        sizes = {(c.width, c.height) for c in cams}
        if len(sizes) > 1:
            raise InputError(f"training views have different sizes {sorted(sizes)}; the survey must use one camera size")
        self._cache[key] = entry
        return entry



def _cv_distortion(cam: Camera) -> np.ndarray | None:
    """OpenCV distortion coefficients of a COLMAP camera, or None for a pinhole."""
    p = list(cam.params)
    m = cam.model.upper()
    if m == "SIMPLE_RADIAL" and len(p) >= 4:
        d = [p[3], 0, 0, 0]
    elif m == "RADIAL" and len(p) >= 5:
        d = [p[3], p[4], 0, 0]
    elif m in ("OPENCV", "FULL_OPENCV") and len(p) >= 8:
        d = p[4:8] + (p[8:12] if m == "FULL_OPENCV" else [])
    else:
        return None
    d = np.asarray(d, dtype=np.float64)
    return d if np.any(np.abs(d) > 0) else None


def _undistort(a: np.ndarray, cam: Camera, dist: np.ndarray, nearest: bool = False) -> np.ndarray:
    # OpenCV puts pixel centres at integers, COLMAP at +0.5: shift the principal point.
    K = cam.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    m1, m2 = cv2.initUndistortRectifyMap(K, dist, None, K, (cam.width, cam.height), cv2.CV_32FC1)
    return cv2.remap(a, m1, m2, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def _read_rgb(path: Path, cam: Camera) -> np.ndarray:
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise InputError(f"image {path} cannot be read; check the survey folder")
    img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    if img.shape[:2] != (cam.height, cam.width):
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return img


def _read_mask(path: Path, cam: Camera) -> np.ndarray | None:
    if not path.is_file():
        return None
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        return None
    m = m.astype(np.float32) / 255.0
    if m.shape != (cam.height, cam.width):
        m = cv2.resize(m, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return m


def _read_depth(path: Path, cam: Camera) -> np.ndarray | None:
    if not path.is_file():
        return None
    d = np.load(path).astype(np.float32)
    d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
    if d.shape != (cam.height, cam.width):
        d = cv2.resize(d, (cam.width, cam.height), interpolation=cv2.INTER_NEAREST)
    return d


def load_views(cameras: dict[str, Camera], image_dir: str | Path, mask_dir: str | Path | None = None,
               depth_dir: str | Path | None = None, names: list[str] | None = None) -> tuple[list[TrainView], list[str]]:
    """Training views from the cameras and the image, mask and inverse-depth folders (undistorted)."""
    image_dir = Path(image_dir)
    notes: list[str] = []
    views: list[TrainView] = []
    missing_masks = 0
    for name in sorted(cameras):
        if names is not None and name not in names:
            continue
        cam = cameras[name]
        path = image_dir / name
        if not path.is_file():
            notes.append(f"{name}: registered but not in {image_dir}; skipped")
            continue
        stem = Path(name).stem
        img = _read_rgb(path, cam)
        mask = _read_mask(Path(mask_dir) / f"{stem}.png", cam) if mask_dir is not None else None
        if mask_dir is not None and mask is None:
            missing_masks += 1
        depth = _read_depth(Path(depth_dir) / f"{stem}.npy", cam) if depth_dir is not None else None
        dist = _cv_distortion(cam)
        if dist is not None:
            img = _undistort(img, cam, dist)
            mask = None if mask is None else _undistort(mask, cam, dist)
            depth = None if depth is None else _undistort(depth, cam, dist, nearest=True)
        pin = Camera(cam.name, cam.K.copy(), cam.cam_from_world.copy(), cam.width, cam.height, "PINHOLE",
                     [cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2]])
        views.append(TrainView(pin, img, mask, depth))
    if missing_masks:
        notes.append(f"{missing_masks} views have no mask in {mask_dir}: trained unmasked")
    return views, notes


def views_from_synthetic(survey: Any, use_depth: bool = True, names: list[str] | None = None) -> list[TrainView]:
    """Training views of a synthetic survey with its ground-truth cameras (world frame = SfM frame).

    Masks are the survey's own "building" labels (the stubbed segmenter of tests and benchmarks),
    inverse depth its ground-truth depth. ``survey`` is a ``bim_align.synthetic.SyntheticSurvey``.
    """
    building = survey.label_id("building")
    views: list[TrainView] = []
    for name in sorted(survey.cameras):
        if names is not None and name not in names:
            continue
        cam = survey.cameras[name]
        img = _read_rgb(Path(survey.images_dir) / name, cam)
        mask = (survey.labels(name) == building).astype(np.float32)
        invd = None
        if use_depth:
            z = survey.depth(name).astype(np.float64)
            ok = np.isfinite(z) & (z > 0)
            invd = np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0).astype(np.float32)
        views.append(TrainView(cam, img, mask, invd))
    return views
