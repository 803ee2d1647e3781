"""One 3DGS alignment phase: optimise a global Sim(3) (and the Gaussians' appearance) against photos.

What the trainer does beyond the paper, and why:
- The rendered image is composited over the *photo itself* (``composite="photo"``): a pixel the
  Gaussians do not cover shows the target, so the loss there is zero. The loss at a pixel becomes
  alpha * |mean colour - photo|: coverage is neither rewarded nor punished, only wrong coverage
  is. A black (or any constant) background instead makes every partly covered pixel near the
  silhouette pay, and the Sim(3) trades scale for coverage - the systematic scale bias the
  prototype measured. The inverse depth is composited the same way.
- Optional calibrated silhouette term (``lambda_silhouette``; every term is computed by name in
  ``losses.loss_dict``): the mesh's own mask at the current
  pose is cast (open3d ray casting) and the Gaussians' alpha is corrected by its own bias against
  that mask, ``A - sg(A - M_mesh)``, before comparing with the target mask. Its value is the mesh
  mask's mismatch and its gradient vanishes exactly when the mesh silhouette matches the target:
  the silhouette pins scale without the one-sigma-wider bias of splatted silhouettes.
- Learning-rate warm-up: the Sim(3) learning rate ramps from zero while the constant initial
  colours become the building's, because Adam's first steps move every parameter by about the
  full learning rate whatever the gradient's size.
- Divergence detection (non-finite values, scale collapse, loss blow-up) with restarts from
  another seed at a smaller learning rate; early stopping when the Sim(3) stops moving; an image
  pyramid so CPU runs start at low resolution; a progress callback.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import torch

from bim_align.align.config import TrainConfig
from bim_align.align.gaussians import GaussianModel
from bim_align.align.losses import LossInputs, loss_dict, loss_weights, weighted_total
from bim_align.align.sim3_torch import Sim3
from bim_align.align.views import TrainView, ViewBank  # noqa: F401 - TrainView re-exported
from bim_align.cameras import Camera
from bim_align.errors import DivergenceError

ProgressFn = Callable[[int, int, dict[str, Any]], None]
RenderFn = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


class MeshSilhouette:
    """The mesh's own mask at the current Sim(3) pose, by ray casting (no gradient)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(faces, np.uint32))
        )
        self._rays: dict[tuple[str, int, int], tuple[np.ndarray, np.ndarray]] = {}

    def _camera_rays(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        key = (cam.name, cam.width, cam.height)
        if key not in self._rays:
            u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
            o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
            # float32: open3d casts in float32 anyway, and a 20 MP view's rays are 0.5 GB in float64
            self._rays[key] = (o.astype(np.float32), d.astype(np.float32))
        return self._rays[key]

    def render(self, cams: list[Camera], delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """[C,H,W] mask (1 where the mesh moved by ``delta`` covers the pixel centre) and inverse z-depth (0 off it)."""
        import open3d as o3d

        inv = np.linalg.inv(delta)
        masks, invd = [], []
        for cam in cams:
            o, d = self._camera_rays(cam)
            # cast in the mesh's frame; t_hit stays the distance along the unit SfM-frame ray
            o2 = o @ inv[:3, :3].T + inv[:3, 3]
            d2 = d @ inv[:3, :3].T
            rays = np.concatenate([o2, d2], 1).astype(np.float32)
            hit = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
            ok = np.isfinite(hit)
            z = np.where(ok, hit, 0.0) * (d @ cam.R[2])
            masks.append(ok.reshape(cam.height, cam.width).astype(np.float32))
            invd.append(
                np.where(ok & (z > 0), 1.0 / np.where(z > 0, z, 1.0), 0.0).reshape(cam.height, cam.width)
            )
        return np.stack(masks), np.stack(invd).astype(np.float32)

    def masks(self, cams: list[Camera], delta: np.ndarray) -> np.ndarray:
        """[C,H,W] float32: 1 where the mesh, moved by ``delta`` (4x4), covers the pixel centre."""
        return self.render(cams, delta)[0]


@dataclass
class TrainResult:
    delta: np.ndarray
    """4x4 similarity this phase applied on top of the previous stage (SfM frame)."""
    history: dict[str, list] = field(default_factory=dict)
    steps: int = 0
    stopped_early: bool = False
    restarts: int = 0
    wall_s: float = 0.0
    time_per_step_s: float = 0.0
    final_loss: float = float("nan")
    notes: list[str] = field(default_factory=list)


class _Diverged(Exception):
    pass


def lr_at(step: int, cfg: TrainConfig, lr_scale: float = 1.0) -> float:
    """Linear warm-up, then exponential decay lr_start -> lr_end over the iterations (paper 3.3)."""
    n = max(1, cfg.iterations - 1)
    frac = min(1.0, step / n)
    lr = cfg.lr_start * (cfg.lr_end / cfg.lr_start) ** frac
    if cfg.warmup_steps > 0 and step < cfg.warmup_steps:
        lr *= (step + 1) / (cfg.warmup_steps + 1)
    return lr * lr_scale


def pyramid_scale(step: int, cfg: TrainConfig) -> float:
    """Render scale at ``step``: levels of halving resolution, the coarsest first, equal step shares."""
    L = max(1, cfg.pyramid_levels)
    level = min(L - 1, step * L // max(1, cfg.iterations))
    return cfg.image_scale * 0.5 ** (L - 1 - level)


def _interior_weight(
    mesh_masks: np.ndarray,
    cams: list[Camera],
    delta: np.ndarray,
    sigma3d: float,
    centroid: np.ndarray,
    band_sigmas: float,
) -> np.ndarray:
    """[C,H,W] 0 within ``band_sigmas`` projected Gaussian sigmas of the mesh's own silhouette, else 1.

    Splatted silhouettes are soft and saturate (alpha = 1 - prod(1 - a_i)), so their 50% contour
    lies outside the mesh edge: photometric and depth residuals there are biased towards a smaller
    building. The band follows the mesh at the current pose; the silhouette term covers it instead.
    """
    s = float(np.cbrt(np.linalg.det(delta[:3, :3])))
    c = delta[:3, :3] @ centroid + delta[:3, 3]
    out = np.ones_like(mesh_masks)
    for k, cam in enumerate(cams):
        z = float(cam.world_to_cam(c[None])[0, 2])
        px = band_sigmas * s * sigma3d * float(cam.K[0, 0]) / max(z, 1e-9)
        r = max(1.0, px)
        m = (mesh_masks[k] > 0.5).astype(np.uint8)
        d_in = cv2.distanceTransform(m, cv2.DIST_L2, 3)
        d_out = cv2.distanceTransform(1 - m, cv2.DIST_L2, 3)
        out[k] = ((np.where(m > 0, d_in, d_out)) > r).astype(np.float32)
    return out


def _composite(
    rgb: torch.Tensor,
    invd: torch.Tensor,
    alpha: torch.Tensor,
    target_rgb: torch.Tensor,
    target_invd: torch.Tensor,
    mode: str,
) -> tuple[torch.Tensor, torch.Tensor]:
    # the renderer's inverse depth is normalised by alpha; un-normalise it so it composites like rgb
    invd = invd * alpha
    if mode == "photo":
        rgb = rgb + (1.0 - alpha[..., None]) * target_rgb
        invd = invd + (1.0 - alpha) * target_invd
    return rgb, invd


def _default_render() -> RenderFn:
    from bim_align.render import render

    return render


def train_phase(
    build_model: Callable[[int], GaussianModel],
    bank: ViewBank,
    cfg: TrainConfig,
    device: torch.device | str = "cpu",
    backend: str = "auto",
    progress: ProgressFn | None = None,
    silhouette: MeshSilhouette | None = None,
    render_fn: RenderFn | None = None,
) -> TrainResult:
    """Run one phase with restarts on divergence. ``build_model(seed)`` samples a fresh Gaussian set."""
    t0 = time.perf_counter()
    notes: list[str] = []
    last_err = ""
    for attempt in range(cfg.max_restarts + 1):
        seed = cfg.seed + 1009 * attempt
        lr_scale = 0.5**attempt
        try:
            res = _train_once(
                build_model(seed),
                bank,
                cfg,
                seed,
                lr_scale,
                device,
                backend,
                progress,
                silhouette,
                render_fn or _default_render(),
            )
        except _Diverged as e:
            last_err = str(e)
            notes.append(f"attempt {attempt} (seed {seed}) diverged: {e}")
            continue
        res.restarts = attempt
        res.notes = notes + res.notes
        res.wall_s = time.perf_counter() - t0
        return res
    raise DivergenceError(
        f"the Sim(3) optimisation diverged {cfg.max_restarts + 1} times (last: {last_err}); "
        "the previous stage's alignment is kept. Try a smaller lr_start or more views_per_step."
    )


def _optimizer(model: GaussianModel, sim3: Sim3, cfg: TrainConfig) -> torch.optim.Adam:
    """Adam over the Sim(3) (its learning rate set per step), the colours and, when learnt, the geometry."""
    groups: list[dict[str, Any]] = [
        {"params": [sim3.log_s, sim3.q, sim3.t], "lr": 0.0, "name": "sim3"},
        {"params": model.appearance_parameters(), "lr": cfg.color_lr, "name": "color"},
    ]
    if cfg.learn_geometry:
        groups.append({"params": [model.opacity_logits], "lr": cfg.opacity_lr, "name": "geometry"})
        groups.append({"params": [model.log_scales, model.quats], "lr": cfg.shape_lr, "name": "geometry"})
    else:
        for p in model.geometry_parameters():
            p.requires_grad_(False)
    return torch.optim.Adam(groups, eps=1e-15)


@dataclass
class _StepContext:
    """What every step of one phase renders with (fixed for the phase)."""

    model: GaussianModel
    cfg: TrainConfig
    device: torch.device
    backend: str
    render: RenderFn
    silhouette: MeshSilhouette | None
    sigma3d: float
    centroid: np.ndarray
    weights: dict[str, float]
    """The loss terms that are on (``loss_weights``)."""


def _loss_inputs(ctx: _StepContext, sim3: Sim3, data: dict[str, Any], idx: torch.Tensor) -> LossInputs:
    """Render the sampled views ``idx`` at the current Sim(3) and gather what the loss terms compare."""
    cfg, device = ctx.cfg, ctx.device
    idx_d = idx.to(device)
    inputs = ctx.model.render_inputs(sim3)
    rgb, invd, alpha = ctx.render(
        inputs["means"],
        inputs["quats"],
        inputs["scales"],
        inputs["opacities"],
        inputs["colors"],
        data["viewmats"][idx_d],
        data["Ks"][idx_d],
        data["width"],
        data["height"],
        sh_degree=inputs["sh_degree"],
        backend=ctx.backend,
    )
    tgt, tgt_d = data["images"][idx_d], data["inv_depth"][idx_d]
    # the masks are moved to the device once, and only when a term reads them
    masks = data["masks"][idx_d] if cfg.mask != "none" or "silhouette" in ctx.weights else None
    weight = masks if cfg.mask != "none" else None
    mesh_m = mesh_d = None
    if ctx.silhouette is not None:
        cams = [data["cameras"][int(i)] for i in idx]
        delta = sim3.matrix()
        mesh_np, mesh_invd = ctx.silhouette.render(cams, delta)
        mesh_m, mesh_d = torch.as_tensor(mesh_np, device=device), torch.as_tensor(mesh_invd, device=device)
        if cfg.silhouette_band > 0:
            keep = torch.as_tensor(
                _interior_weight(mesh_np, cams, delta, ctx.sigma3d, ctx.centroid, cfg.silhouette_band),
                device=device,
            )
            weight = keep if weight is None else weight * keep
    rgb_c, invd_c = _composite(rgb, invd, alpha, tgt, tgt_d, cfg.composite)
    return LossInputs(
        rgb=rgb_c,
        target_rgb=tgt,
        weight=weight,
        inv_depth=invd_c,
        target_inv_depth=tgt_d,
        depth_normaliser=data["depth_median"][idx_d],
        alpha=alpha,
        target_mask=masks,
        mesh_mask=mesh_m,
        mesh_inv_depth=mesh_d,
    )


class _DivergenceWatch:
    """Non-finite values, scale collapse or explosion, loss blow-up against the smoothed early loss."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.ema: float | None = None
        self.ref: float | None = None

    def check(self, step: int, loss: float, sim3: Sim3) -> None:
        cfg = self.cfg
        if not all(torch.isfinite(p).all() for p in (sim3.log_s, sim3.q, sim3.t)):
            raise _Diverged(f"non-finite Sim(3) at step {step}")
        if abs(float(sim3.log_s.detach())) > math.log(cfg.max_scale_change):
            raise _Diverged(f"scale left [1/{cfg.max_scale_change}, {cfg.max_scale_change}] at step {step}")
        self.ema = loss if self.ema is None else 0.9 * self.ema + 0.1 * loss
        if step == min(4, cfg.iterations - 1):
            self.ref = self.ema
        if self.ref is not None and self.ema > cfg.blowup_factor * self.ref:
            raise _Diverged(
                f"loss blew up ({self.ema:.4g} > {cfg.blowup_factor} x {self.ref:.4g}) at step {step}"
            )


_HISTORY = ("step", "loss", "log_s", "q", "t", "angle_deg", "lr")


def _train_once(
    model: GaussianModel,
    bank: ViewBank,
    cfg: TrainConfig,
    seed: int,
    lr_scale: float,
    device: torch.device | str,
    backend: str,
    progress: ProgressFn | None,
    silhouette: MeshSilhouette | None,
    render: RenderFn,
) -> TrainResult:
    device = torch.device(device)
    model = model.to(device)
    sim3 = Sim3(model.centroid(), model.radius()).to(device)
    gen = torch.Generator().manual_seed(int(seed))
    opt = _optimizer(model, sim3, cfg)
    K = min(cfg.views_per_step, len(bank))
    hist: dict[str, list] = {k: [] for k in _HISTORY}
    every = max(1, cfg.iterations // cfg.history_points)
    weights = loss_weights(cfg, depth=bank.has_depth, mesh=silhouette is not None)
    ctx = _StepContext(
        model,
        cfg,
        device,
        backend,
        render,
        silhouette,
        float(model.log_scales.detach()[:, :2].exp().median()),
        model.centroid(),
        weights,
    )
    watch = _DivergenceWatch(cfg)
    snapshot = sim3.params()
    stopped = False
    step = 0
    t_loop = time.perf_counter()
    last_loss = float("nan")
    for step in range(cfg.iterations):
        lr = lr_at(step, cfg, lr_scale)
        for g in opt.param_groups:
            if g["name"] == "sim3":
                g["lr"] = lr
        data = bank.at(pyramid_scale(step, cfg))
        idx = torch.randperm(len(bank), generator=gen)[:K]
        terms = loss_dict(_loss_inputs(ctx, sim3, data, idx), weights, cfg)
        loss = weighted_total(terms, weights)
        lv = float(loss.detach())
        if not math.isfinite(lv):
            raise _Diverged(f"non-finite loss at step {step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sim3.renormalize_()
        last_loss = lv
        watch.check(step, lv, sim3)
        p = sim3.params()
        if step % every == 0 or step == cfg.iterations - 1:
            for k, v in zip(
                _HISTORY, (step, lv, p["log_s"], p["q"], p["t"], p["angle_deg"], lr), strict=True
            ):
                hist[k].append(v)
        if progress is not None:
            parts = {k: float(v.detach()) for k, v in terms.items()}
            progress(
                step + 1,
                cfg.iterations,
                {"loss": lv, **parts, "scale": math.exp(p["log_s"]), "angle_deg": p["angle_deg"], "lr": lr},
            )
        # early stopping: the Sim(3) barely moved over the last window (after the warm-up)
        if cfg.early_stop_window > 0 and (step + 1) % cfg.early_stop_window == 0:
            moved = sim3.motion(snapshot)
            snapshot = p
            if step + 1 >= cfg.warmup_steps + 2 * cfg.early_stop_window and moved < cfg.early_stop_tol:
                stopped = True
                break
    steps = step + 1
    loop_s = time.perf_counter() - t_loop
    return TrainResult(
        delta=sim3.matrix(),
        history=hist,
        steps=steps,
        stopped_early=stopped,
        time_per_step_s=loop_s / max(1, steps),
        final_loss=last_loss,
    )
