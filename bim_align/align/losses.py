"""The training loss of the paper, equations (1)-(3), in pure PyTorch.

Per view i:  L^i = l_rgb (L_rgb^i . M_i) + l_depth (L_depth^i . M_i),
             L_rgb = (1 - l_dssim) L1 + l_dssim (1 - SSIM),
and the step loss is the mean over the K sampled views. Masks are weights in [0, 1]; every masked
mean divides by the mask's mass so the loss does not depend on how much of the view the building
fills. SSIM uses the usual 11x11 Gaussian window (sigma 1.5), as in 3DGS.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def gaussian_window(size: int = 11, sigma: float = 1.5, channels: int = 3,
                    dtype: torch.dtype = torch.float32, device: torch.device | str = "cpu") -> torch.Tensor:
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


def rgb_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
             lambda_dssim: float = 0.2) -> torch.Tensor:
    """Equation (2) with the mask of (1): (1 - l) L1 + l D-SSIM per image [B]."""
    l1 = (pred - target).abs().mean(-1)
    dssim = 1.0 - ssim_map(pred, target)
    return (1 - lambda_dssim) * masked_mean(l1, mask) + lambda_dssim * masked_mean(dssim, mask)


def inverse_depth_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None,
                       normaliser: torch.Tensor | None = None) -> torch.Tensor:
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


def total_loss(pred_rgb: torch.Tensor, target_rgb: torch.Tensor, mask: torch.Tensor | None,
               pred_invdepth: torch.Tensor | None = None, target_invdepth: torch.Tensor | None = None,
               lambda_rgb: float = 1.0, lambda_depth: float = 0.1, lambda_dssim: float = 0.2,
               depth_normaliser: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, float]]:
    """Equation (3): the mean over the batch of views of equation (1). Returns (loss, parts)."""
    l_rgb = rgb_loss(pred_rgb, target_rgb, mask, lambda_dssim)
    loss = lambda_rgb * l_rgb
    parts = {"rgb": float(l_rgb.detach().mean())}
    if lambda_depth > 0 and pred_invdepth is not None and target_invdepth is not None:
        l_d = inverse_depth_loss(pred_invdepth, target_invdepth, mask, depth_normaliser)
        loss = loss + lambda_depth * l_d
        parts["depth"] = float(l_d.detach().mean())
    return loss.mean(), parts
