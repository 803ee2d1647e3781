"""The training loss of the paper, equations (1)-(3), in pure PyTorch.

Per view i:  L^i = l_rgb (L_rgb^i . M_i) + l_depth (L_depth^i . M_i),
             L_rgb = (1 - l_dssim) L1 + l_dssim (1 - SSIM),
and the step loss is the mean over the K sampled views. Masks are weights in [0, 1]; every masked
mean divides by the mask's mass so the loss does not depend on how much of the view the building
fills. SSIM uses the usual 11x11 Gaussian window (sigma 1.5), as in 3DGS.

The whole step objective is here, by name (as nerfstudio splatfacto's ``get_loss_dict``):
``loss_weights`` says which terms are on and with what weight (from the ``TrainConfig`` and what the
views carry), ``loss_dict`` computes each term that is on, ``weighted_total`` sums them; the trainer
logs every term. ``stage_loss_config`` holds the run-time changes a stage makes to the loss settings.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from bim_align.align.config import TrainConfig

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def gaussian_window(
    size: int = 11,
    sigma: float = 1.5,
    channels: int = 3,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Separable-Gaussian 2D window as a depthwise conv weight [channels, 1, size, size]."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    w2 = g[:, None] * g[None, :]
    return w2.expand(channels, 1, size, size).contiguous()


def ssim_map(x: torch.Tensor, y: torch.Tensor, window: torch.Tensor | None = None) -> torch.Tensor:
    """Per-pixel SSIM of images [B,H,W,C] in [0,1] -> [B,H,W] (mean over channels).

    Borders are zero-padded like the reference 3DGS implementation.
    """
    if x.shape != y.shape:
        raise ValueError(f"ssim_map: shapes differ {tuple(x.shape)} vs {tuple(y.shape)}")
    C = x.shape[-1]
    if window is None:
        window = gaussian_window(channels=C, dtype=x.dtype, device=x.device)
    a = x.permute(0, 3, 1, 2)
    b = y.permute(0, 3, 1, 2)
    pad = window.shape[-1] // 2

    def blur(v: torch.Tensor) -> torch.Tensor:
        return F.conv2d(v, window, padding=pad, groups=C)

    mu_a, mu_b = blur(a), blur(b)
    saa = blur(a * a) - mu_a**2
    sbb = blur(b * b) - mu_b**2
    sab = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + SSIM_C1) * (2 * sab + SSIM_C2)
    den = (mu_a**2 + mu_b**2 + SSIM_C1) * (saa + sbb + SSIM_C2)
    return (num / den).mean(1)


def ssim(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of images [B,H,W,C] -> [B]."""
    return ssim_map(x, y).mean(dim=(1, 2))


def masked_mean(v: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
    """Per-image weighted mean of v [B,H,W] with weights [B,H,W] (None: plain mean) -> [B]."""
    if weight is None:
        return v.mean(dim=(1, 2))
    return (v * weight).sum(dim=(1, 2)) / weight.sum(dim=(1, 2)).clamp_min(1e-6)


def rgb_loss(
    pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None, lambda_dssim: float = 0.2
) -> torch.Tensor:
    """Equation (2) with the mask of (1): (1 - l) L1 + l D-SSIM per image [B]."""
    l1 = (pred - target).abs().mean(-1)
    dssim = 1.0 - ssim_map(pred, target)
    return (1 - lambda_dssim) * masked_mean(l1, mask) + lambda_dssim * masked_mean(dssim, mask)


def inverse_depth_loss(
    pred: torch.Tensor,
    target: torch.Tensor,
    mask: torch.Tensor | None,
    normaliser: torch.Tensor | None = None,
) -> torch.Tensor:
    """L1 between rendered and target inverse depth [B,H,W] where the target is valid (>0) -> [B].

    ``normaliser`` ([B], e.g. the median target inverse depth) makes the term relative, so its
    weight means the same whatever the SfM frame's scale.
    """
    valid = (target > 0).to(pred.dtype)
    w = valid if mask is None else valid * mask
    err = (pred - target).abs()
    if normaliser is not None:
        err = err / normaliser.clamp_min(1e-12)[:, None, None]
    return masked_mean(err, w) * (w.sum(dim=(1, 2)) > 0).to(pred.dtype)


# --- the step objective by name ---------------------------------------------------------------------

LOSS_TERMS = ("rgb", "depth", "silhouette")
"""Every term ``loss_dict`` knows, in the order they are summed."""


@dataclass
class LossInputs:
    """What one step compares, for K views of H x W pixels.

    Args:
        rgb: [K,H,W,3] the render composited over its background (``TrainConfig.composite``).
        target_rgb: [K,H,W,3] the photos in [0, 1].
        weight: [K,H,W] per-pixel weight of the rgb and depth terms (mask times the silhouette band); None: 1.
        inv_depth: [K,H,W] the render's inverse depth, composited like ``rgb``; None: no depth term.
        target_inv_depth: [K,H,W] the target inverse depth (0 where unknown).
        depth_normaliser: [K] per-view scale of the depth residual (the median target inverse depth).
        alpha: [K,H,W] the render's accumulated opacity.
        target_mask: [K,H,W] the target building mask of the silhouette term.
        mesh_mask: [K,H,W] the mesh's own mask at the current pose (None: not cast).
        mesh_inv_depth: [K,H,W] the mesh's own inverse depth at the current pose (None: not cast).
    """

    rgb: torch.Tensor
    target_rgb: torch.Tensor
    weight: torch.Tensor | None = None
    inv_depth: torch.Tensor | None = None
    target_inv_depth: torch.Tensor | None = None
    depth_normaliser: torch.Tensor | None = None
    alpha: torch.Tensor | None = None
    target_mask: torch.Tensor | None = None
    mesh_mask: torch.Tensor | None = None
    mesh_inv_depth: torch.Tensor | None = None


def loss_weights(cfg: TrainConfig, *, depth: bool, mesh: bool) -> dict[str, float]:
    """The terms that are on, with their weights: a term is on when its weight is positive and its inputs exist.

    ``depth``: the views carry target inverse depth; ``mesh``: the mesh's own silhouette is cast each step
    (``MeshSilhouette``), which the silhouette term needs.
    """
    weights = {
        "rgb": cfg.lambda_rgb,
        "depth": cfg.lambda_depth if depth else 0.0,
        "silhouette": cfg.lambda_silhouette if mesh else 0.0,
    }
    return {k: float(w) for k, w in weights.items() if w > 0}


def calibrated_inverse_depth(
    inv_depth: torch.Tensor,
    target_inv_depth: torch.Tensor,
    mesh_mask: torch.Tensor,
    mesh_inv_depth: torch.Tensor,
) -> torch.Tensor:
    """[K,H,W] value from the mesh's own inverse depth (the target's off the mesh), gradient from the splats.

    Alpha compositing weights the nearer of overlapping oblique disks more, so splatted inverse depth reads
    nearer than the surface and the depth term shrinks the building (measured -0.8 % in 150 fine steps).
    """
    mesh_c = mesh_mask * mesh_inv_depth + (1.0 - mesh_mask) * target_inv_depth
    return inv_depth - (inv_depth - mesh_c).detach()


def calibrated_silhouette_loss(
    alpha: torch.Tensor, mesh_mask: torch.Tensor, target_mask: torch.Tensor
) -> torch.Tensor:
    """Scalar: value mean (M_mesh - M)^2, gradient 2 (M_mesh - M) dA/dtheta, zero at the truth.

    The Gaussians' alpha is corrected by its own bias against the mesh's mask, ``A - sg(A - M_mesh)``, so
    the term pins scale without the one-sigma-wider bias of splatted silhouettes.
    """
    calibrated = alpha - (alpha - mesh_mask).detach()
    return ((calibrated - target_mask) ** 2).mean()


def _need(x: LossInputs, term: str, *names: str) -> None:
    missing = [n for n in names if getattr(x, n) is None]
    if missing:
        raise ValueError(
            f"loss term '{term}' is on but its inputs {missing} are missing; turn it off in "
            "loss_weights (its weight 0) or pass them"
        )


def loss_dict(x: LossInputs, weights: Mapping[str, float], cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """Each term of ``weights`` (unweighted, a scalar: the mean over the K views), by name.

    rgb: equation (2) under ``x.weight``; depth: relative inverse-depth L1 under ``x.weight``, its value from
    the mesh's own depth when ``cfg.calibrate_depth`` and the mesh is cast; silhouette: the calibrated
    silhouette term against ``x.target_mask``.
    """
    unknown = set(weights) - set(LOSS_TERMS)
    if unknown:
        raise ValueError(f"unknown loss terms {sorted(unknown)}; the terms are {list(LOSS_TERMS)}")
    terms: dict[str, torch.Tensor] = {}
    if "rgb" in weights:
        terms["rgb"] = rgb_loss(x.rgb, x.target_rgb, x.weight, cfg.lambda_dssim).mean()
    if "depth" in weights:
        _need(x, "depth", "inv_depth", "target_inv_depth")
        inv = x.inv_depth
        if cfg.calibrate_depth and x.mesh_mask is not None and x.mesh_inv_depth is not None:
            inv = calibrated_inverse_depth(inv, x.target_inv_depth, x.mesh_mask, x.mesh_inv_depth)
        terms["depth"] = inverse_depth_loss(inv, x.target_inv_depth, x.weight, x.depth_normaliser).mean()
    if "silhouette" in weights:
        _need(x, "silhouette", "alpha", "mesh_mask", "target_mask")
        terms["silhouette"] = calibrated_silhouette_loss(x.alpha, x.mesh_mask, x.target_mask)
    return terms


def weighted_total(terms: Mapping[str, torch.Tensor], weights: Mapping[str, float]) -> torch.Tensor:
    """The step loss: the sum of each term times its weight, in ``LOSS_TERMS`` order."""
    names = [k for k in LOSS_TERMS if k in terms]
    if not names:
        raise ValueError(
            "no loss term is on: give lambda_rgb, lambda_depth or lambda_silhouette a positive weight"
        )
    total = weights[names[0]] * terms[names[0]]
    for k in names[1:]:
        total = total + weights[k] * terms[k]
    return total


def stage_loss_config(
    cfg: TrainConfig, *, target_masks: bool, geometric_masks: bool = False
) -> tuple[TrainConfig, list[str]]:
    """The loss settings a stage runs with once it knows its inputs (the one place they change at run time).

    ``target_masks``: every training view has the configured mask (else the silhouette term is off, said in a
    note); ``geometric_masks``: those masks come from a no-weights segmenter whose outline is only as exact as
    the building cloud, so ``cfg.silhouette_with_projected_masks`` (when set) replaces ``lambda_silhouette``.
    """
    notes: list[str] = []
    if target_masks and geometric_masks and cfg.silhouette_with_projected_masks is not None:
        cfg = cfg.model_copy(update={"lambda_silhouette": cfg.silhouette_with_projected_masks})
    if cfg.lambda_silhouette > 0 and not (target_masks and cfg.mask != "none"):
        notes.append("silhouette term off: no target masks")
        cfg = cfg.model_copy(update={"lambda_silhouette": 0.0})
    return cfg, notes
