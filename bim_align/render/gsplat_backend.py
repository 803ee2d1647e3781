"""The gsplat backend (CUDA), with the torch backend's conventions.

gsplat's own "ED" depth is expected depth divided by alpha; we need the expected *inverse* depth,
so we composite 1/z as a fourth colour channel instead. Colours are evaluated by our SH code (the
same 3DGS basis, +0.5, clamped at 0, view direction from the camera centre) and handed to gsplat as
per-view RGB, so both backends share everything but the rasterizer itself.
"""

from __future__ import annotations

import torch

from .projection import view_colors
from .torch_backend import check_inputs, finish


def gsplat_available() -> bool:
    if not torch.cuda.is_available():
        return False
    try:
        import gsplat  # noqa: F401
    except Exception:  # noqa: BLE001 - a gsplat that fails to import for any reason is not available
        return False
    return True


def render_gsplat(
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
    tile_size: int | None = None,
    eps2d: float = 0.3,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render with ``gsplat.rasterization``; same arguments and outputs as ``render_torch``."""
    import gsplat

    check_inputs(means, quats, scales, opacities, colors, viewmats, Ks)
    viewmats = viewmats.to(means.dtype)
    Ks = Ks.to(means.dtype)
    rgb = view_colors(means, colors, viewmats, sh_degree)  # [C, N, 3]
    z = torch.einsum("cj,nj->cn", viewmats[:, 2, :3], means) + viewmats[:, 2, 3:4]
    # Culled Gaussians get no weight in gsplat, so their 1/z value never shows; keep it finite.
    inv_z = 1.0 / torch.where(z > near, z, torch.ones_like(z))
    feats = torch.cat([rgb, inv_z[..., None]], -1)  # [C, N, 4]
    render_colors, render_alphas, _ = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        feats,
        viewmats,
        Ks,
        width,
        height,
        near_plane=near,
        far_plane=far,
        eps2d=eps2d,
        sh_degree=None,
        packed=False,
        tile_size=tile_size or 16,
        backgrounds=None,
        render_mode="RGB",
        rasterize_mode="classic",
    )
    return finish(render_colors, render_alphas[..., 0], backgrounds)
