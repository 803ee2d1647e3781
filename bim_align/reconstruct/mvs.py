"""Our CPU multi-view stereo in torch: plane sweep with NCC, local refinement, consistency, fusion.

Per reference view:
1. source views from SfM covisibility (shared sparse points, enough triangulation angle);
2. depth range from the sparse points the view sees;
3. a fronto-parallel plane sweep, uniform in inverse depth, scoring each hypothesis by windowed
   NCC against each source view and averaging the best half of the sources (robust to occlusion);
4. a second, finer sweep around each pixel's winner, then parabolic sub-step interpolation;
5. pixels with too little texture or too low a score are dropped.
Then every depth is checked against the other views' depth maps (forward-backward reprojection
and relative depth agreement) and kept only where at least ``min_consistent_views`` agree; the
surviving pixels are back-projected and fused into one coloured cloud on a voxel grid whose size
is a multiple of the median pixel footprint (the cloud's own resolution, not a magic number).

Depths are z-depth in SfM units, in the pinhole geometry of the SfM camera (images are undistorted
to the same K before matching).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from bim_align.cameras import Camera, undistort_image
from bim_align.io.colmap import SparseModel
from bim_align.reconstruct.config import DenseConfig


@dataclass
class MvsView:
    """One view at MVS resolution."""

    camera: Camera
    """Pinhole camera at MVS resolution (SfM pose)."""
    gray: torch.Tensor
    """[H,W] float32 intensities in [0,1]."""
    rgb: np.ndarray
    """[H,W,3] uint8 colours."""
    depth_min: float
    depth_max: float


# --- images ---------------------------------------------------------------------------------------


def mvs_scale(camera: Camera, max_image_size: int) -> float:
    return min(1.0, max_image_size / max(camera.width, camera.height))


def load_view(
    image_bgr: np.ndarray, camera: Camera, cfg: DenseConfig, depth_range: tuple[float, float]
) -> MvsView:
    h, w = image_bgr.shape[:2]
    if (h, w) != (camera.height, camera.width):  # a photo decoded at a reduced size: the camera follows
        camera = camera.scaled(w / camera.width)
        camera.width, camera.height = w, h
    # replicate the border: a black band would score as texture in the NCC windows
    img = undistort_image(image_bgr, camera, replicate=True)
    f = mvs_scale(camera, cfg.max_image_size)
    cam = camera.scaled(f)
    if f < 1.0:
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    gray = torch.from_numpy(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float32) / 255.0)
    return MvsView(cam.pinhole(), gray, rgb, *depth_range)


# --- view selection and depth ranges --------------------------------------------------------------


def select_source_views(model: SparseModel, num_sources: int, min_angle_deg: float) -> dict[str, list[str]]:
    """For each registered view, the views sharing most sparse points at a useful baseline.

    A pair whose median triangulation angle over shared points is under ``min_angle_deg`` gives
    depth too noisy to use, so it is ranked after every pair with enough baseline.
    """
    names = sorted(model.cameras)
    sets = {n: set(model.visibility[n].tolist()) for n in names}
    centers = {n: model.cameras[n].center for n in names}
    out: dict[str, list[str]] = {}
    for r in names:
        scored = []
        for s in names:
            if s == r:
                continue
            shared = np.fromiter(sets[r] & sets[s], dtype=np.int64)
            if len(shared) == 0:
                continue
            X = model.points[shared]
            a = X - centers[r]
            b = X - centers[s]
            cosang = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
            angle = float(np.degrees(np.median(np.arccos(np.clip(cosang, -1, 1)))))
            good = angle >= min_angle_deg
            scored.append((good, len(shared) * min(1.0, angle / (2 * min_angle_deg)), s))
        scored.sort(key=lambda x: (x[0], x[1]), reverse=True)
        out[r] = [s for _, _, s in scored[:num_sources]]
    return out


def sparse_depth_range(model: SparseModel, name: str, margin: float) -> tuple[float, float] | None:
    """Depth range of the view from its visible sparse points (2nd-98th percentile, widened by ``margin``)."""
    idx = model.visibility.get(name)
    if idx is None or len(idx) < 3:
        return None
    _, z = model.cameras[name].project(model.points[idx])
    z = z[z > 0]
    if len(z) < 3:
        return None
    lo, hi = np.percentile(z, [2, 98])
    return float(lo * (1 - margin)), float(hi * (1 + margin))


# --- photometric cost -----------------------------------------------------------------------------


def _box_sum(x: torch.Tensor, w: int) -> torch.Tensor:
    """Sum over a w x w window (zero outside), separable shifted adds: 5x faster than avg_pool2d on CPU."""
    r = w // 2
    p = F.pad(x, (r, r, r, r))
    H, W = x.shape[-2], x.shape[-1]
    rows = p[..., :, 0:W].clone()
    for k in range(1, w):
        rows += p[..., :, k : k + W]
    out = rows[..., 0:H, :].clone()
    for k in range(1, w):
        out += rows[..., k : k + H, :]
    return out


def _box(x: torch.Tensor, w: int) -> torch.Tensor:
    """Mean over the part of a w x w window inside the image; x [B,H,W]."""
    count = _box_sum(torch.ones(1, *x.shape[-2:]), w)
    return _box_sum(x, w) / count


class _Pair:
    """Pre-computed geometry to warp a source view into the reference for any per-pixel depth."""

    def __init__(self, ref: Camera, src: Camera, rays: torch.Tensor):
        rel = src.cam_from_world @ np.linalg.inv(ref.cam_from_world)
        A = src.K @ rel[:3, :3]
        b = src.K @ rel[:3, 3]
        self.A_rays = torch.from_numpy(A.astype(np.float32)) @ rays  # [3, HW]
        self.b = torch.from_numpy(b.astype(np.float32)).view(3, 1)
        self.w, self.h = src.width, src.height

    def grid(self, depth: torch.Tensor) -> torch.Tensor:
        """depth [B,HW] -> sampling grid [B,H?,..] in normalised coords, flat [B,HW,2]; invalid -> outside."""
        p = depth.unsqueeze(1) * self.A_rays.unsqueeze(0) + self.b.unsqueeze(0)  # [B,3,HW]
        z = p[:, 2]
        zs = torch.where(z > 1e-6, z, torch.full_like(z, 1e-6))
        u = p[:, 0] / zs
        v = p[:, 1] / zs
        gx = u / self.w * 2 - 1  # align_corners=False: pixel centres at +0.5
        gy = v / self.h * 2 - 1
        bad = z <= 1e-6
        gx = torch.where(bad, torch.full_like(gx, 3.0), gx)
        return torch.stack([gx, gy], -1)


class NccCost:
    """Windowed NCC of the reference against warped sources, for batches of per-pixel depths."""

    def __init__(
        self,
        ref: MvsView,
        sources: Sequence[MvsView],
        window: int,
        min_texture: float,
        shift_windows: bool = False,
    ):
        self.ref = ref
        self.shift_windows = shift_windows
        self.sources = sources
        self.window = window
        cam = ref.camera
        H, W = cam.height, cam.width
        self.H, self.W = H, W
        u, v = torch.meshgrid(
            torch.arange(W, dtype=torch.float32) + 0.5,
            torch.arange(H, dtype=torch.float32) + 0.5,
            indexing="xy",
        )
        pix = torch.stack([u.reshape(-1), v.reshape(-1), torch.ones(H * W)], 0)
        self.rays = torch.from_numpy(np.linalg.inv(cam.K).astype(np.float32)) @ pix  # z = 1
        self.pairs = [_Pair(cam, s.camera, self.rays) for s in sources]
        g = ref.gray.unsqueeze(0)
        self.mu_r = _box(g, window)
        var_r = (_box(g * g, window) - self.mu_r**2).clamp_min(0)
        self.sigma_r = var_r.sqrt()
        self.textured = self.sigma_r[0] >= min_texture
        self.src_imgs = [s.gray.view(1, 1, *s.gray.shape) for s in sources]
        self.count = _box_sum(torch.ones(1, H, W), window)
        self.margin_x = (window // 2 + 0.5) * 2 / W
        self.margin_y = (window // 2 + 0.5) * 2 / H

    def ncc(self, depth: torch.Tensor) -> torch.Tensor:
        """depth [B,H,W] -> NCC [S,B,H,W]; -1 where a source does not see the pixel."""
        B = depth.shape[0]
        flat = depth.reshape(B, -1)
        g = self.ref.gray.unsqueeze(0)
        out = []
        for pair, img in zip(self.pairs, self.src_imgs):
            grid = pair.grid(flat).view(B, self.H, self.W, 2)
            warped = F.grid_sample(
                img.expand(B, -1, -1, -1), grid, mode="bilinear", padding_mode="zeros", align_corners=False
            ).squeeze(1)
            # A window reaching outside the source is unreliable: keep the centre half a window inside.
            inside = (grid[..., 0].abs() <= 1 - self.margin_x) & (grid[..., 1].abs() <= 1 - self.margin_y)
            stats = _box_sum(torch.cat([warped, warped * warped, warped * g], 0), self.window) / self.count
            mu_s, m2, mrs = stats[:B], stats[B : 2 * B], stats[2 * B :]
            var_s = (m2 - mu_s**2).clamp_min(0)
            cross = mrs - mu_s * self.mu_r
            n = cross / (var_s.sqrt() * self.sigma_r + 1e-4)
            out.append(torch.where(inside, n, torch.full_like(n, -1.0)))
        return torch.stack(out, 0)

    def score(self, depth: torch.Tensor, top_k: int) -> torch.Tensor:
        """Mean of the best ``top_k`` source NCCs: [B,H,W]."""
        n = self.ncc(depth)
        if self.shift_windows:
            # Shiftable windows: a pixel takes the best of the windows that contain it, so next to
            # a depth edge a window lying wholly on the pixel's own surface wins (less fattening).
            S, B, H, W = n.shape
            r = self.window // 2
            n = F.max_pool2d(n.reshape(S * B, 1, H, W), self.window, stride=1, padding=r).reshape(S, B, H, W)
        k = min(top_k, n.shape[0])
        return n.topk(k, dim=0).values.mean(0)


def _parabola(c_m: torch.Tensor, c_0: torch.Tensor, c_p: torch.Tensor) -> torch.Tensor:
    """Sub-step offset in [-0.5, 0.5] of the maximum of a parabola through three scores."""
    den = c_m - 2 * c_0 + c_p
    off = 0.5 * (c_m - c_p) / torch.where(den.abs() > 1e-9, den, torch.full_like(den, -1e-9))
    return torch.where(den < 0, off, torch.zeros_like(off)).clamp(-0.5, 0.5)


def sweep(
    cost: NccCost, inv_planes: torch.Tensor, top_k: int, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Winner-take-all over inverse-depth hypotheses; per-pixel inverse-depth maps [D,H,W] or planes [D].

    Returns (best inverse depth [H,W] with parabolic refinement, best score [H,W]).
    """
    H, W = cost.H, cost.W
    D = inv_planes.shape[0]
    per_pixel = inv_planes.dim() == 3
    scores = torch.empty(D, H, W)
    for i in range(0, D, chunk):
        inv = inv_planes[i : i + chunk]
        if not per_pixel:
            inv = inv.view(-1, 1, 1).expand(-1, H, W)
        scores[i : i + chunk] = cost.score(1.0 / inv, top_k)
    best_score, best = scores.max(0)
    im = (best - 1).clamp(0, D - 1)
    ip = (best + 1).clamp(0, D - 1)
    s_m = scores.gather(0, im[None])[0]
    s_p = scores.gather(0, ip[None])[0]
    off = _parabola(s_m, best_score, s_p)
    off = torch.where((best > 0) & (best < D - 1), off, torch.zeros_like(off))
    full = inv_planes if per_pixel else inv_planes.view(-1, 1, 1).expand(-1, H, W)
    g0 = full.gather(0, best[None])[0]
    step = (full.gather(0, ip[None])[0] - full.gather(0, im[None])[0]) / (ip - im).clamp_min(1)
    return g0 + off * step, best_score


def estimate_depth(
    ref: MvsView, sources: Sequence[MvsView], cfg: DenseConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H,W] (0 = invalid) and NCC score [H,W] of one reference view."""
    if not sources:
        z = np.zeros((ref.camera.height, ref.camera.width), np.float32)
        return z, z.copy()
    cost = NccCost(ref, sources, cfg.ncc_window, cfg.min_texture, cfg.shift_windows)
    top_k = max(1, math.ceil(len(sources) / 2))
    inv_near, inv_far = 1.0 / ref.depth_min, 1.0 / ref.depth_max
    D = cfg.num_depth_planes
    planes = torch.linspace(inv_far, inv_near, D)
    inv, score = sweep(cost, planes, top_k, chunk=cfg.plane_chunk)
    step = (inv_near - inv_far) / (D - 1)
    # Finer sweeps: each a comb around every pixel's current winner covering +-refine_span of the
    # previous step, so the step shrinks by (R-1)/(2 span) per pass at a fraction of the first cost.
    R = cfg.refine_steps
    if R > 1:
        for _ in range(cfg.refine_passes):
            offs = torch.linspace(-cfg.refine_span, cfg.refine_span, R).view(-1, 1, 1) * step
            comb = (inv.unsqueeze(0) + offs).clamp(inv_far * 0.5, inv_near * 2)
            inv, score = sweep(cost, comb, top_k, chunk=cfg.plane_chunk)
            step = step * 2 * cfg.refine_span / (R - 1)
    depth = 1.0 / inv.clamp_min(1e-12)
    ok = cost.textured & (score >= cfg.min_ncc) & (depth >= ref.depth_min) & (depth <= ref.depth_max)
    depth = torch.where(ok, depth, torch.zeros_like(depth))
    return depth.numpy().astype(np.float32), score.numpy().astype(np.float32)


# --- geometric consistency and fusion -------------------------------------------------------------


def _backproject(cam: Camera, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels with depth > 0 -> (flat indices, world points [N,3])."""
    W = depth.shape[1]
    idx = np.flatnonzero(depth.ravel() > 0)
    v, u = np.divmod(idx, W)
    pix = np.stack([u + 0.5, v + 0.5, np.ones_like(u, dtype=np.float64)], 1)
    Xc = (pix @ np.linalg.inv(cam.K).T) * depth.ravel()[idx, None]
    Xw = (Xc - cam.t) @ cam.R  # R^T (Xc - t)
    return idx, Xw


def _sample_depth(D: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth at sub-pixel locations: bilinear where the four neighbours are valid and close, else nearest.

    Bilinear sampling lets a source's depth estimate the same 3D point the reference proposes; near
    depth edges (neighbours disagreeing by more than 5 %) nearest keeps surfaces from mixing.
    """
    H, W = D.shape
    x = uv[:, 0] - 0.5
    y = uv[:, 1] - 0.5
    x0 = np.clip(np.floor(x).astype(np.int64), 0, W - 1)
    y0 = np.clip(np.floor(y).astype(np.int64), 0, H - 1)
    x1 = np.clip(x0 + 1, 0, W - 1)
    y1 = np.clip(y0 + 1, 0, H - 1)
    fx = np.clip(x - x0, 0, 1)
    fy = np.clip(y - y0, 0, 1)
    d00, d01, d10, d11 = D[y0, x0], D[y0, x1], D[y1, x0], D[y1, x1]
    bil = d00 * (1 - fx) * (1 - fy) + d01 * fx * (1 - fy) + d10 * (1 - fx) * fy + d11 * fx * fy
    quad = np.stack([d00, d01, d10, d11], 1)
    lo, hi = quad.min(1), quad.max(1)
    smooth = (lo > 0) & (hi - lo < 0.05 * hi)
    ni = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, W - 1)
    nj = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, H - 1)
    return np.where(smooth, bil, D[nj, ni])


def consistency_counts(
    views: dict[str, MvsView],
    depths: dict[str, np.ndarray],
    neighbours: dict[str, list[str]],
    cfg: DenseConfig,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per view, how many neighbour depth maps agree with each pixel (forward-backward), and the
    mean of the agreeing depths (the reference's own and each agreeing source's, seen from the
    reference), which averages the matching noise of several views."""
    counts: dict[str, np.ndarray] = {}
    fused: dict[str, np.ndarray] = {}
    for r, ref in views.items():
        D = depths[r]
        cnt = np.zeros(D.size, np.int32)
        zsum = D.ravel().astype(np.float64).copy()
        idx, X = _backproject(ref.camera, D)
        for s in neighbours.get(r, []):
            if s not in depths:
                continue
            sc = views[s].camera
            uv, z = sc.project(X)
            ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < sc.width) & (uv[:, 1] < sc.height)
            ok_i = np.flatnonzero(ok)
            ds = _sample_depth(depths[s], uv[ok_i])
            has = ds > 0
            ok_i, ds = ok_i[has], ds[has]
            rel = np.abs(z[ok_i] - ds) / ds
            # back-project the source's own depth at that pixel and reproject into the reference
            pix = np.concatenate([uv[ok_i], np.ones((len(ok_i), 1))], 1)
            Xs = ((pix @ np.linalg.inv(sc.K).T) * ds[:, None] - sc.t) @ sc.R
            uv_back, z_back = ref.camera.project(Xs)
            v0, u0 = np.divmod(idx[ok_i], D.shape[1])
            err = np.hypot(uv_back[:, 0] - (u0 + 0.5), uv_back[:, 1] - (v0 + 0.5))
            agree = (rel < cfg.depth_rel_tolerance) & (err < cfg.max_reproj_px)
            cnt[idx[ok_i[agree]]] += 1
            zsum[idx[ok_i[agree]]] += z_back[agree]
        counts[r] = cnt.reshape(D.shape)
        fused[r] = (zsum / (cnt + 1)).reshape(D.shape).astype(np.float32)
    return counts, fused


def free_space_violations(
    views: dict[str, MvsView], depths: dict[str, np.ndarray], margin: float
) -> dict[str, np.ndarray]:
    """Per view and pixel, how many other views see clearly past its 3D point.

    A point another view's depth map puts well behind it (by more than ``margin`` of the depth)
    lies in space that view sees through: typically a background pixel next to a silhouette that
    took the foreground's depth ("edge fattening"), floating in front of the true surface.
    """
    out: dict[str, np.ndarray] = {}
    for r, ref in views.items():
        D = depths[r]
        viol = np.zeros(D.size, np.int32)
        idx, X = _backproject(ref.camera, D)
        for s, view in views.items():
            if s == r:
                continue
            sc = view.camera
            uv, z = sc.project(X)
            ui = np.floor(uv[:, 0]).astype(np.int64)
            vi = np.floor(uv[:, 1]).astype(np.int64)
            ok = np.flatnonzero((z > 0) & (ui >= 0) & (vi >= 0) & (ui < sc.width) & (vi < sc.height))
            ds = depths[s][vi[ok], ui[ok]]
            bad = (ds > 0) & (z[ok] < ds * (1 - margin))
            viol[idx[ok[bad]]] += 1
        out[r] = viol.reshape(D.shape)
    return out


def fuse(
    views: dict[str, MvsView], depths: dict[str, np.ndarray], voxel_factor: float
) -> tuple[np.ndarray, np.ndarray, float]:
    """Back-project every valid depth, merge on a voxel grid; return (points, colours uint8, voxel size)."""
    pts, cols, footprints = [], [], []
    for name, view in views.items():
        idx, X = _backproject(view.camera, depths[name])
        if len(idx) == 0:
            continue
        pts.append(X)
        cols.append(view.rgb.reshape(-1, 3)[idx])
        footprints.append(np.median(depths[name].ravel()[idx]) / view.camera.K[0, 0])
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8), 0.0
    P = np.concatenate(pts)
    C = np.concatenate(cols).astype(np.float64)
    voxel = float(voxel_factor * np.median(footprints))
    keys = np.floor((P - P.min(0)) / voxel).astype(np.int64)
    _, inv, n = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    Pm = np.zeros((len(n), 3))
    Cm = np.zeros((len(n), 3))
    np.add.at(Pm, inv, P)
    np.add.at(Cm, inv, C)
    Pm /= n[:, None]
    Cm /= n[:, None]
    return Pm, np.clip(Cm.round(), 0, 255).astype(np.uint8), voxel


def run_torch_mvs(
    model: SparseModel,
    images: dict[str, np.ndarray],
    cfg: DenseConfig,
    log: Callable[[str], None] | None = None,
) -> tuple[dict[str, MvsView], dict[str, np.ndarray], dict]:
    """Depth maps for every registered view; returns (views, filtered depths at MVS resolution, stats)."""
    # Flush-to-zero speeds the sweep's exp/NCC up, but it is process-global CPU state (MXCSR): left
    # on, it breaks later code that relies on denormals (scipy's cKDTree recursed until the stack
    # overflowed on BIM samples). Scope it to this function.
    torch.set_flush_denormal(True)
    try:
        return _run_torch_mvs(model, images, cfg, log)
    finally:
        torch.set_flush_denormal(False)


def _run_torch_mvs(
    model: SparseModel,
    images: dict[str, np.ndarray],
    cfg: DenseConfig,
    log: Callable[[str], None] | None = None,
) -> tuple[dict[str, MvsView], dict[str, np.ndarray], dict]:
    import time

    times = {"load_s": 0.0, "sweep_s": 0.0, "consistency_s": 0.0}
    t = time.perf_counter()
    neighbours = select_source_views(model, cfg.num_source_views, cfg.min_triangulation_angle_deg)
    views: dict[str, MvsView] = {}
    for name, cam in model.cameras.items():
        rng = sparse_depth_range(model, name, cfg.depth_range_margin)
        if rng is None or name not in images:
            continue
        views[name] = load_view(images[name], cam, cfg, rng)
    times["load_s"] = time.perf_counter() - t
    raw: dict[str, np.ndarray] = {}
    t = time.perf_counter()
    for i, (name, view) in enumerate(sorted(views.items())):
        srcs = [views[s] for s in neighbours.get(name, []) if s in views]
        raw[name], _ = estimate_depth(view, srcs, cfg)
        if log:
            log(f"mvs {i + 1}/{len(views)} {name}: {np.count_nonzero(raw[name])} px")
    times["sweep_s"] = time.perf_counter() - t
    t = time.perf_counter()
    counts, averaged = consistency_counts(views, raw, neighbours, cfg)
    filtered = {
        n: np.where(counts[n] >= cfg.min_consistent_views, averaged[n], 0).astype(np.float32) for n in raw
    }
    n_free = 0
    if cfg.max_free_space_violations >= 0:
        viol = free_space_violations(views, filtered, cfg.free_space_margin)
        for n, dmap in filtered.items():
            drop = (viol[n] > cfg.max_free_space_violations) & (dmap > 0)
            n_free += int(drop.sum())
            dmap[drop] = 0
    times["consistency_s"] = time.perf_counter() - t
    n_raw = sum(int(np.count_nonzero(d)) for d in raw.values())
    n_ok = sum(int(np.count_nonzero(d)) for d in filtered.values())
    stats = {
        **{k: round(v, 3) for k, v in times.items()},
        "raw_pixels": n_raw,
        "consistent_pixels": n_ok,
        "free_space_dropped": n_free,
        "views": len(views),
    }
    return views, filtered, stats
