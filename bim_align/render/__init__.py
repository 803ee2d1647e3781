"""Differentiable Gaussian splatting: one interface, a pure-torch backend (CPU, any device) and gsplat (CUDA).

    rgb, inv_depth, alpha = render(means, quats, scales, opacities, colors, viewmats, Ks, W, H)

Conventions (both backends):
- means [N,3] world; quats [N,4] wxyz (normalised inside); scales [N,3] linear std-devs;
  opacities [N] in [0,1]; colors [N,3] RGB or [N,K,3] SH (degree ``sh_degree`` or sqrt(K)-1;
  evaluated along camera centre -> mean, +0.5, clamped at 0, as 3DGS).
- viewmats [C,4,4] cam_from_world (OpenCV: x right, y down, z forward); Ks [C,3,3] pinhole.
- pixel (i, j) has its centre at (i + 0.5, j + 0.5): a Gaussian projecting to (10.5, 20.5) peaks
  at rgb[:, 20, 10].
- rgb [C,H,W,3] = sum_i w_i c_i + (1 - alpha) background; alpha [C,H,W] = sum_i w_i;
  inv_depth [C,H,W] = (sum_i w_i / z_i) / alpha, the expected inverse depth of the covered part,
  DIVIDED BY ALPHA (0 where alpha = 0; multiply by alpha for the un-normalised sum). z_i is the
  camera-frame depth of Gaussian i's mean.
- 3DGS rules: EWA projection with 0.3 px^2 dilation, Gaussians with z <= near (or >= far) culled,
  alpha = min(0.99, o exp(-sigma)), contributions with alpha < 1/255 skipped, a pixel stops before
  the Gaussian that would take its transmittance below 1e-4.

Backends. "gsplat": ``gsplat.rasterization`` on CUDA (colours and 1/z passed as per-view features
so conventions match exactly). "torch": on CPU, projection and compositing run in small C kernels
(``_kernels.c``, built with the system C compiler on first use and cached, called through ctypes
on ``set_render_threads(n)`` worker threads, default 2) with hand-written backward passes; on other
devices, without a compiler, or when cameras need gradients it uses pure torch (autograd projection,
tile compositor with a hand-written backward). ``render_dense`` is the naive reference. Callers
that train on CPU should ``torch.set_num_threads(1)``: the kernels bring their own parallelism and
PyTorch's 2-thread OpenMP stalls when another process holds a core.
"""

from __future__ import annotations

from typing import Literal

import torch

from .cpu_kernels import get_threads as get_render_threads
from .cpu_kernels import set_threads as set_render_threads
from .gsplat_backend import gsplat_available, render_gsplat
from .options import DEFAULT_OPTIONS, SMOOTH_OPTIONS, RasterOptions
from .reference import render_dense
from .torch_backend import render_torch

Backend = Literal["auto", "torch", "gsplat"]

__all__ = [
    "DEFAULT_OPTIONS",
    "SMOOTH_OPTIONS",
    "RasterOptions",
    "get_render_threads",
    "gsplat_available",
    "render",
    "render_dense",
    "render_gsplat",
    "render_torch",
    "resolve_backend",
    "set_render_threads",
]


def resolve_backend(backend: Backend, device: torch.device | str) -> str:
    """ "auto" -> "gsplat" when the tensors are on CUDA and gsplat imports, else "torch"."""
    if backend == "auto":
        return "gsplat" if torch.device(device).type == "cuda" and gsplat_available() else "torch"
    if backend == "gsplat" and not gsplat_available():
        raise RuntimeError(
            "render backend 'gsplat' needs CUDA and the gsplat package "
            "(pip install 'bim-align[cuda]'); use backend='torch' or 'auto'"
        )
    if backend not in ("torch", "gsplat"):
        raise ValueError(f"render backend must be 'auto', 'torch' or 'gsplat', got {backend!r}")
    return backend


def render(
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
    backend: Backend = "auto",
    near: float = 0.01,
    tile_size: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Render C views of N Gaussians -> (rgb [C,H,W,3], inv_depth [C,H,W], alpha [C,H,W]).

    Differentiable w.r.t. means, quats, scales, opacities, colors (and backgrounds). ``backgrounds``
    is [C,3] (default black). ``tile_size`` None picks one per resolution. See the module docstring.
    """
    which = resolve_backend(backend, means.device)
    kw = {"backgrounds": backgrounds, "sh_degree": sh_degree, "near": near, "tile_size": tile_size}
    if which == "gsplat":
        return render_gsplat(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw)
    return render_torch(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **kw)
