"""The torch backend: EWA projection (autograd) + tile compositing (hand-written backward)."""

from __future__ import annotations

import torch

from . import cpu_kernels
from .options import DEFAULT_OPTIONS, RasterOptions
from .projection import project, project_c, view_colors
from .rasterize import auto_tile_size, composite, composite_c


def check_inputs(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
) -> None:
    n = means.shape[0]
    problems = []
    if means.shape != (n, 3):
        problems.append(f"means must be [N,3], got {tuple(means.shape)}")
    if quats.shape != (n, 4):
        problems.append(f"quats must be [N,4] (wxyz), got {tuple(quats.shape)}")
    if scales.shape != (n, 3):
        problems.append(f"scales must be [N,3] (linear), got {tuple(scales.shape)}")
    if opacities.shape != (n,):
        problems.append(f"opacities must be [N] in [0,1], got {tuple(opacities.shape)}")
    if not (colors.shape[:1] == (n,) and colors.shape[-1] == 3 and colors.dim() in (2, 3)):
        problems.append(f"colors must be [N,3] RGB or [N,K,3] SH, got {tuple(colors.shape)}")
    if viewmats.dim() != 3 or viewmats.shape[1:] != (4, 4):
        problems.append(f"viewmats must be [C,4,4] cam_from_world, got {tuple(viewmats.shape)}")
    if Ks.shape != (viewmats.shape[0], 3, 3):
        problems.append(f"Ks must be [C,3,3] matching viewmats, got {tuple(Ks.shape)}")
    if problems:
        raise ValueError("render: " + "; ".join(problems))


def finish(
    feats: torch.Tensor, alpha: torch.Tensor, backgrounds: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """[C,H,W,4] composited (rgb, 1/z) and [C,H,W] alpha -> (rgb + background, inv_depth, alpha).

    inv_depth is the alpha-normalised expected inverse depth sum_i w_i / z_i / alpha (0 where alpha = 0).
    """
    rgb = feats[..., :3]
    if backgrounds is not None:
        bg = backgrounds.to(rgb.dtype).reshape(-1, 3).expand(rgb.shape[0], 3)  # [3] or [C, 3]
        rgb = rgb + (1.0 - alpha)[..., None] * bg[:, None, None, :]
    inv_depth = feats[..., 3] / alpha.clamp_min(1e-10)
    return rgb, inv_depth, alpha


def render_torch(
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
    options: RasterOptions = DEFAULT_OPTIONS,
    chunk: int = 32,
    impl: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render C views with the CPU/any-device rasterizer; see ``bim_align.render.render`` for conventions.

    ``options`` exposes the 3DGS thresholds (tests smooth them). ``impl`` picks the compositor:
    "c" (per-pixel C kernels, CPU only), "tiles" (pure torch, any device, ``chunk`` splats per
    tile per round) or "auto" (C where it builds, else torch).
    """
    check_inputs(means, quats, scales, opacities, colors, viewmats, Ks)
    viewmats = viewmats.to(means.dtype)
    Ks = Ks.to(means.dtype)
    lib = _c_kernels(means, viewmats, Ks, tile_size or 8, impl)
    tile = tile_size or auto_tile_size(width, height, "c" if lib is not None else "tiles")
    if lib is not None:
        return _render_c(
            means,
            quats,
            scales,
            opacities,
            colors,
            viewmats,
            Ks,
            width,
            height,
            backgrounds,
            sh_degree,
            near,
            far,
            tile,
            options,
            lib,
        )
    if impl == "c":
        raise RuntimeError(
            "render impl 'c' needs CPU tensors, tile_size <= 16, constant cameras and a C compiler"
        )
    proj = project(means, quats, scales, opacities, viewmats, Ks, width, height, near, far, options)
    rgb = view_colors(means, colors, viewmats, sh_degree)
    inv_z = 1.0 / torch.where(proj.valid, proj.depths, torch.ones_like(proj.depths))
    feats_all = torch.cat([rgb, inv_z[..., None]], -1)  # [C, N, 4]
    outs, alphas = [], []
    for c in range(viewmats.shape[0]):
        ids = torch.nonzero(proj.valid[c])[:, 0]
        args = (
            proj.means2d[c, ids],
            proj.conics[c, ids],
            opacities[ids],
            feats_all[c, ids],
            proj.radii[c, ids],
            proj.depths[c, ids],
            width,
            height,
            tile,
            options,
        )
        img, a = composite(*args, chunk=chunk)
        outs.append(img)
        alphas.append(a)
    return finish(torch.stack(outs), torch.stack(alphas), backgrounds)


def _c_kernels(means: torch.Tensor, viewmats: torch.Tensor, Ks: torch.Tensor, tile: int, impl: str):
    """The C kernels when ``impl`` allows them and they apply (CPU, fixed cameras, tile <= 16)."""
    if impl not in ("auto", "c") or means.device.type != "cpu" or tile > 16:
        return None
    if viewmats.requires_grad or Ks.requires_grad:
        return None  # the C projection has no camera gradients; autograd's projection does
    return cpu_kernels.load(means.dtype)


def _render_c(
    means,
    quats,
    scales,
    opacities,
    colors,
    viewmats,
    Ks,
    width,
    height,
    backgrounds,
    sh_degree,
    near,
    far,
    tile,
    options,
    lib,
):
    rgb = view_colors(means, colors, viewmats, sh_degree)
    outs, alphas = [], []
    for c in range(viewmats.shape[0]):
        m2, cn, z, radii, valid = project_c(
            means, quats, scales, opacities, viewmats[c], Ks[c], width, height, near, far, options, lib
        )
        inv_z = 1.0 / torch.where(valid, z, torch.ones_like(z))
        feats = torch.cat([rgb[c], inv_z[:, None]], -1)
        img, a = composite_c(m2, cn, opacities, feats, radii, z, width, height, tile, options, valid=valid)
        outs.append(img)
        alphas.append(a)
    return finish(torch.stack(outs), torch.stack(alphas), backgrounds)
