"""Training views of the 3DGS stages: photos, masks and inverse depth held at the working size.

Memory does not grow with the photos' size: ``load_views`` reads no pixels, it records where they
are; the ``ViewBank`` decodes each view straight to the size a render scale needs (reduced JPEG
decoding, ``bim_align.io.images.read_image``), one photo at a time, and keeps the views on the host
as uint8 RGB and uint8 masks (inverse depth float32); each step moves only its K sampled views to
the device and converts them to float there. ``max_views`` caps a large survey by a greedy set
cover of the building cloud, so the kept views still see all of the building.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from bim_align.cameras import Camera, undistort_image
from bim_align.errors import InputError
from bim_align.io.images import budget_size, read_image


@dataclass
class ViewFiles:
    """Where a view's pixels are on disk; the bank decodes them at the size it renders at."""

    image: Path
    mask: Path | None = None
    """A mask PNG (255 = building) at any size: it is resized to the render size."""
    depth: Path | None = None
    """An inverse-depth ``.npy`` (0 = invalid) at any size; undistorted with the photo as the mask is."""
    distorted: Camera | None = None
    """The photo's own (distorted) camera when it has a lens model: undistorted at the render size."""


@dataclass
class TrainView:
    """One training view: a pinhole camera and its pixels, in memory or on disk (``files``)."""

    camera: Camera
    image: np.ndarray | None = None
    """[H,W,3] uint8, or float32 in [0,1]; None: read from ``files`` at the render size."""
    mask: np.ndarray | None = None
    """[H,W] float in [0,1] or uint8 0-255 (building = 1 / 255), or None for no mask."""
    inv_depth: np.ndarray | None = None
    """[H,W] float32 target inverse depth, 0 where invalid."""
    files: ViewFiles | None = None

    @property
    def has_mask(self) -> bool:
        return self.mask is not None or (self.files is not None and self.files.mask is not None)

    @property
    def has_depth(self) -> bool:
        return self.inv_depth is not None or (self.files is not None and self.files.depth is not None)


def _resize_weighted(a: np.ndarray, w: int, h: int, valid: np.ndarray | None = None) -> np.ndarray:
    """Area-resize; with ``valid`` average only valid values (invalid stays 0)."""
    if valid is None:
        return cv2.resize(a, (w, h), interpolation=cv2.INTER_AREA)
    num = cv2.resize((a * valid).astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    den = cv2.resize(valid.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    out = np.where(den > 0.5, num / np.maximum(den, 1e-6), 0.0)
    return out.astype(np.float32)


def _to_u8(a: np.ndarray) -> np.ndarray:
    if a.dtype == np.uint8:
        return a
    return np.clip(np.asarray(a, np.float32) * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _resize_u8(a: np.ndarray, w: int, h: int) -> np.ndarray:
    a = _to_u8(a)
    if a.shape[:2] == (h, w):
        return a
    interp = cv2.INTER_AREA if w < a.shape[1] else cv2.INTER_LINEAR
    return cv2.resize(a, (w, h), interpolation=interp)


def sized_camera(camera: Camera, w: int, h: int) -> Camera:
    """``camera`` for its image resized to exactly w x h (per-axis ratios kept when rounding differs)."""
    W, H = camera.width, camera.height
    cam = camera.scaled(w / W)
    cam = Camera(cam.name, cam.K, cam.cam_from_world, w, h, cam.model, cam.params)
    cam.K[1, :] *= (h / H) / (w / W)
    return cam


def view_pixels(v: TrainView, w: int, h: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """(RGB uint8 [h,w,3], mask uint8 [h,w] or None, inverse depth float32 [h,w] or None) of one view at w x h."""
    f = v.files
    if v.image is not None:
        img = _resize_u8(v.image, w, h)
    else:
        assert f is not None, "a TrainView needs an image or files"
        img = read_image(f.image, (w, h))
    mask = None
    if v.mask is not None:
        mask = _resize_u8(v.mask, w, h)
    elif f is not None and f.mask is not None:
        m = cv2.imread(str(f.mask), cv2.IMREAD_GRAYSCALE)
        mask = None if m is None else _resize_u8(m, w, h)
    depth = v.inv_depth
    if depth is None and f is not None and f.depth is not None and f.depth.is_file():
        depth = np.load(f.depth)
    if depth is not None:
        d = np.asarray(depth, np.float32)
        d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
        depth = d if d.shape == (h, w) else _resize_weighted(d, w, h, (d > 0).astype(np.float32))
    if f is not None and f.distorted is not None and f.distorted.has_distortion:
        dcam = sized_camera(f.distorted, w, h)
        if v.image is None:
            img = undistort_image(img, dcam)
        if v.mask is None and mask is not None:
            mask = undistort_image(mask, dcam)
        if v.inv_depth is None and depth is not None:
            depth = undistort_image(depth, dcam, nearest=True)
    return img, mask, depth


class HostStack:
    """Views stacked on the host; indexing moves only the chosen views to the device, as float32.

    uint8 stacks are divided by 255 on the device (a quarter of the float32 transfer).
    """

    def __init__(self, host: np.ndarray, device: torch.device, unit: bool):
        self.host = torch.from_numpy(np.ascontiguousarray(host))
        self.device = device
        self.unit = unit
        self.moved = 0
        """How many views have been moved to the device so far (for tests and benchmarks)."""

    def __len__(self) -> int:
        return int(self.host.shape[0])

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(self.host.shape)

    @property
    def nbytes(self) -> int:
        return int(self.host.numel() * self.host.element_size())

    def __getitem__(self, idx: Any) -> torch.Tensor:
        if isinstance(idx, torch.Tensor):
            idx = idx.cpu()
        sel = self.host[idx]
        self.moved += 1 if sel.dim() < self.host.dim() else int(sel.shape[0])
        out = sel.to(self.device).float()
        return out / 255.0 if self.unit else out


class ViewBank:
    """The training views per render scale, held on the host at that scale's size (built once per scale)."""

    def __init__(self, views: list[TrainView], device: torch.device | str = "cpu"):
        if not views:
            raise InputError(
                "no training views: the reconstruction has no registered image that is also in the survey"
            )
        self.views = views
        self.device = torch.device(device)
        self._cache: dict[float, dict[str, Any]] = {}

    def __len__(self) -> int:
        return len(self.views)

    @property
    def has_mask(self) -> bool:
        return all(v.has_mask for v in self.views)

    @property
    def has_depth(self) -> bool:
        return any(v.has_depth for v in self.views)

    def host_bytes(self) -> int:
        """Bytes of pixels the bank holds on the host over all the scales built so far."""
        return sum(e[k].nbytes for e in self._cache.values() for k in ("images", "masks", "inv_depth"))

    def at(self, scale: float) -> dict[str, Any]:
        key = round(float(scale), 6)
        if key in self._cache:
            return self._cache[key]
        sizes = set()
        for v in self.views:
            W, H = v.camera.width, v.camera.height
            sizes.add((max(8, round(W * scale)), max(8, round(H * scale))))
        if len(sizes) > 1:
            raise InputError(
                f"training views have different sizes {sorted(sizes)}; the survey must use one camera size"
            )
        ((w, h),) = sizes
        n = len(self.views)
        imgs = np.empty((n, h, w, 3), np.uint8)
        masks = np.full((n, h, w), 255, np.uint8)
        depths = np.zeros((n, h, w), np.float32)
        cams, med = [], []
        for k, v in enumerate(self.views):
            cams.append(sized_camera(v.camera, w, h))
            # one view decoded at a time, straight into its slot
            imgs[k], m, d = view_pixels(v, w, h)
            if m is not None:
                masks[k] = m
            if d is not None:
                depths[k] = d
            pos = depths[k][depths[k] > 0]
            med.append(float(np.median(pos)) if pos.size else 1.0)
        dev = self.device
        entry = {
            "cameras": cams,
            "width": w,
            "height": h,
            "images": HostStack(imgs, dev, unit=True),
            "masks": HostStack(masks, dev, unit=True),
            "inv_depth": HostStack(depths, dev, unit=False),
            "depth_median": torch.as_tensor(med, dtype=torch.float32, device=dev),
            "Ks": torch.as_tensor(np.stack([c.K for c in cams]), dtype=torch.float32, device=dev),
            "viewmats": torch.as_tensor(
                np.stack([c.cam_from_world for c in cams]), dtype=torch.float32, device=dev
            ),
        }
        self._cache[key] = entry
        return entry


def working_camera(camera: Camera, max_long_side: int | None = None) -> Camera:
    """The pinhole camera of the photo at its working size (long side at most ``max_long_side``)."""
    w, h = budget_size(camera.width, camera.height, max_long_side)
    cam = sized_camera(camera, w, h) if (w, h) != (camera.width, camera.height) else camera
    return cam.pinhole()


def visible_points(camera: Camera, points: np.ndarray, cells: int = 32, tolerance: float = 0.1) -> np.ndarray:
    """Indices of the points the camera sees: in its frustum and not behind the cloud's own surface.

    A coarse z-buffer (``cells`` along the long side) stands in for the surface: a point more than
    ``tolerance`` (relative) behind the nearest point of its cell is hidden (the back of the building).
    """
    uv, z = camera.project(points)
    ok = (z > 0) & np.isfinite(uv).all(1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return idx
    size = max(camera.width, camera.height) / cells
    cx = (uv[idx, 0] / size).astype(np.int64)
    cy = (uv[idx, 1] / size).astype(np.int64)
    key = cy * (cells + 1) + cx
    zmin = np.full((cells + 1) ** 2, np.inf)
    np.minimum.at(zmin, key, z[idx])
    return idx[z[idx] <= zmin[key] * (1.0 + tolerance)]


def select_views(
    cameras: dict[str, Camera], points: np.ndarray | None, max_views: int, max_points: int = 20000
) -> list[str]:
    """At most ``max_views`` view names that keep the building covered (greedy set cover, then depth).

    Each pick takes the view seeing the most points still seen fewer than ``depth`` times by the
    picks so far; when no view adds any, ``depth`` grows (a second look at every point, ...). Without
    points the views are spread evenly over the sorted names (the flight order).
    """
    names = sorted(cameras)
    if len(names) <= max_views:
        return names
    if points is None or len(points) == 0:
        idx = np.linspace(0, len(names) - 1, max_views).round().astype(int)
        return [names[i] for i in sorted(set(idx.tolist()))]
    P = np.asarray(points, np.float64)
    if len(P) > max_points:  # coverage needs a sample, not every point
        P = P[np.random.default_rng(0).choice(len(P), max_points, replace=False)]
    vis = [visible_points(cameras[n], P) for n in names]
    seen = np.zeros(len(P), np.int64)
    picked: list[int] = []
    free = set(range(len(names)))
    depth = 1
    while len(picked) < max_views and free:
        gains = {i: int(np.count_nonzero(seen[vis[i]] < depth)) for i in free}
        best = max(sorted(gains), key=lambda i: gains[i])
        if gains[best] == 0:
            if depth > len(names):  # nothing visible from the rest: fill in name order
                best = min(free)
            else:
                depth += 1
                continue
        picked.append(best)
        free.discard(best)
        seen[vis[best]] += 1
    return [names[i] for i in sorted(picked)]


def read_cover_points(path: str | Path, max_points: int = 20000) -> np.ndarray | None:
    """The building cloud's points (a sample) for ``select_views``, or None without a cloud file."""
    p = Path(path)
    if not p.is_file():
        return None
    import open3d as o3d

    P = np.asarray(o3d.io.read_point_cloud(str(p)).points, np.float64)
    if len(P) > max_points:
        P = P[np.random.default_rng(0).choice(len(P), max_points, replace=False)]
    return P if len(P) else None


def load_views(
    cameras: dict[str, Camera],
    image_dir: str | Path,
    mask_dir: str | Path | None = None,
    depth_dir: str | Path | None = None,
    names: list[str] | None = None,
    *,
    max_long_side: int | None = None,
    max_views: int | None = None,
    cover_points: np.ndarray | None = None,
) -> tuple[list[TrainView], list[str]]:
    """Training views of the cameras with the image, mask and inverse-depth folders; no pixels are read here.

    Each view's camera is the undistorted pinhole of its photo at the working size (long side at most
    ``max_long_side``; None: the photo's size); masks and depth maps may be stored at any size. With
    more than ``max_views`` views, ``select_views`` keeps the ones that cover ``cover_points``.
    """
    image_dir = Path(image_dir)
    notes: list[str] = []
    candidates: dict[str, Camera] = {}
    for name in sorted(cameras):
        if names is not None and name not in names:
            continue
        if not (image_dir / name).is_file():
            notes.append(f"{name}: registered but not in {image_dir}; skipped")
            continue
        candidates[name] = cameras[name]
    chosen = sorted(candidates)
    if max_views is not None and len(chosen) > max_views:
        chosen = select_views(candidates, cover_points, max_views)
        how = (
            "covering the building cloud"
            if cover_points is not None and len(cover_points)
            else "evenly spaced"
        )
        notes.append(f"{len(chosen)} of {len(candidates)} views kept (max_views {max_views}, {how})")
    views: list[TrainView] = []
    missing_masks = 0
    for name in chosen:
        cam = cameras[name]
        stem = Path(name).stem
        mask = Path(mask_dir) / f"{stem}.png" if mask_dir is not None else None
        if mask is not None and not mask.is_file():
            missing_masks += 1
            mask = None
        depth = Path(depth_dir) / f"{stem}.npy" if depth_dir is not None else None
        if depth is not None and not depth.is_file():
            depth = None
        distorted = cam if cam.has_distortion else None
        views.append(
            TrainView(
                working_camera(cam, max_long_side), files=ViewFiles(image_dir / name, mask, depth, distorted)
            )
        )
    if missing_masks:
        notes.append(f"{missing_masks} views have no mask in {mask_dir}: trained unmasked")
    return views, notes


def views_from_synthetic(
    survey: Any, use_depth: bool = True, names: list[str] | None = None
) -> list[TrainView]:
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
        img = read_image(Path(survey.images_dir) / name, (cam.width, cam.height))
        mask = (survey.labels(name) == building).astype(np.uint8) * 255
        invd = None
        if use_depth:
            z = survey.depth(name).astype(np.float64)
            ok = np.isfinite(z) & (z > 0)
            invd = np.where(ok, 1.0 / np.where(ok, z, 1.0), 0.0).astype(np.float32)
        views.append(TrainView(cam, img, mask, invd))
    return views
