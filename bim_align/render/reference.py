"""Naive dense reference renderer: every splat against every pixel, plain autograd.

It shares the projection with the torch backend but composites independently (no tiles, no boxes,
cumprod transmittance, weights summed for alpha), so tests of the tile compositor and its
hand-written backward compare against it. It is also the baseline of benchmarks/render.py.
Memory is bounded by processing pixels in chunks under activation checkpointing.
"""

from __future__ import annotations

import torch
from torch.utils.checkpoint import checkpoint

from .options import DEFAULT_OPTIONS, RasterOptions
from .projection import project, view_colors
from .torch_backend import check_inputs, finish


def _dense_chunk(
    px: torch.Tensor,
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opac: torch.Tensor,
    feats: torch.Tensor,
    opts: RasterOptions,
) -> torch.Tensor:
    """Depth-sorted splats [M] against pixel centres [Q, 2] -> [Q, D + 1] (features, alpha)."""
    d = px[None, :, :] - means2d[:, None, :]  # [M, Q, 2]
    a, b, c = conics[:, 0:1], conics[:, 1:2], conics[:, 2:3]
    sigma = 0.5 * a * d[..., 0] ** 2 + b * d[..., 0] * d[..., 1] + 0.5 * c * d[..., 1] ** 2
    alpha = torch.clamp(opac[:, None] * torch.exp(-sigma), max=opts.alpha_max)
    alpha = (
        torch.where(alpha >= opts.alpha_min, alpha, torch.zeros_like(alpha)) if opts.alpha_min > 0 else alpha
    )
    t_incl = torch.cumprod(1.0 - alpha, 0)
    t_excl = torch.cat([torch.ones_like(t_incl[:1]), t_incl[:-1]], 0)
    alive = torch.cumprod((t_incl >= opts.t_min).to(alpha.dtype), 0)
    w = alpha * t_excl * alive  # [M, Q]
    return torch.cat([w.t() @ feats, w.sum(0)[:, None]], 1)


def render_dense(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    *,
    backgrounds: torch.Tensor | None = None,
    sh_degree: int | None = None,
    near: float = 0.01,
    far: float = 1e10,
    options: RasterOptions = DEFAULT_OPTIONS,
    pixel_chunk: int = 2048,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Same contract as ``render_torch``, computed densely (O(N H W) time, O(N pixel_chunk) memory)."""
    check_inputs(means, quats, scales, opacities, colors, viewmats, Ks)
    proj = project(means, quats, scales, opacities, viewmats, Ks, width, height, near, far, options)
    rgb = view_colors(means, colors, viewmats, sh_degree)
    inv_z = 1.0 / torch.where(proj.valid, proj.depths, torch.ones_like(proj.depths))
    feats_all = torch.cat([rgb, inv_z[..., None]], -1)
    ys, xs = torch.meshgrid(
        torch.arange(height, dtype=means.dtype, device=means.device) + 0.5,
        torch.arange(width, dtype=means.dtype, device=means.device) + 0.5,
        indexing="ij",
    )
    px = torch.stack([xs.reshape(-1), ys.reshape(-1)], -1)
    views = []
    for c in range(viewmats.shape[0]):
        ids = torch.nonzero(proj.valid[c])[:, 0]
        ids = ids[torch.argsort(proj.depths[c, ids].detach())]
        args = (proj.means2d[c, ids], proj.conics[c, ids], opacities[ids], feats_all[c, ids])
        parts = []
        for s in range(0, px.shape[0], pixel_chunk):
            q = px[s : s + pixel_chunk]
            if torch.is_grad_enabled():
                parts.append(checkpoint(_dense_chunk, q, *args, options, use_reentrant=False))
            else:
                parts.append(_dense_chunk(q, *args, options))
        views.append(torch.cat(parts, 0).reshape(height, width, -1))
    v = torch.stack(views)
    return finish(v[..., :4], v[..., 4], backgrounds)
