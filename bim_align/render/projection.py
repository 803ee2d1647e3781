"""EWA splatting of 3D Gaussians into pinhole views (Zwicker et al. 2002, as used by 3DGS/gsplat).

Everything here is plain differentiable torch on [C, N] tensors; it is cheap (O(C N)) next to the
compositing, so autograd handles its backward.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import torch

from .options import RasterOptions
from .sh import eval_sh, sh_degree_from_coeffs


def quat_to_rotmat(quats: torch.Tensor) -> torch.Tensor:
    """wxyz quaternions [..., 4] (normalised here) -> rotation matrices [..., 3, 3]."""
    q = quats / quats.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def covariances(quats: torch.Tensor, scales: torch.Tensor) -> torch.Tensor:
    """World-frame covariances R S S^T R^T [N, 3, 3] from wxyz quaternions and linear scales."""
    M = quat_to_rotmat(quats) * scales[..., None, :]
    return M @ M.transpose(-1, -2)


def view_colors(
    means: torch.Tensor, colors: torch.Tensor, viewmats: torch.Tensor, sh_degree: int | None
) -> torch.Tensor:
    """Per-view RGB [C, N, 3]: colours as given, or SH evaluated along centre->mean (+0.5, clamped >= 0)."""
    C = viewmats.shape[0]
    if colors.dim() == 2:
        return colors[None].expand(C, -1, -1)
    degree = sh_degree_from_coeffs(colors.shape[-2]) if sh_degree is None else sh_degree
    R = viewmats[:, :3, :3]
    centres = -(R.transpose(-1, -2) @ viewmats[:, :3, 3:4])[..., 0]  # [C, 3]
    dirs = means[None] - centres[:, None]
    return torch.clamp_min(eval_sh(degree, colors[None].expand(C, -1, -1, -1), dirs) + 0.5, 0.0)


@dataclass
class Projection:
    """Splats of N Gaussians in C views. Invalid entries (culled) hold finite junk."""

    means2d: torch.Tensor
    """[C, N, 2] projected centres, px (pixel (i, j) has its centre at (i + 0.5, j + 0.5))."""
    conics: torch.Tensor
    """[C, N, 3] inverse 2D covariance (a, b, c) of the dilated splat: sigma = a dx^2/2 + b dx dy + c dy^2/2."""
    depths: torch.Tensor
    """[C, N] camera-frame z of the means."""
    radii: torch.Tensor
    """[C, N, 2] half-extent (x, y) in px of the box outside which alpha < alpha_min (no grad)."""
    valid: torch.Tensor
    """[C, N] bool: in front of the near plane, inside the far plane, touching the image."""


def project(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
    options: RasterOptions,
) -> Projection:
    """EWA projection with gsplat's Jacobian clamp (1.3x the field of view) and the eps2d dilation."""
    R = viewmats[:, :3, :3]
    t = viewmats[:, :3, 3]
    pc = torch.einsum("cij,nj->cni", R, means) + t[:, None]  # [C, N, 3]
    cov_c = R[:, None] @ covariances(quats, scales)[None] @ R[:, None].transpose(-1, -2)  # [C, N, 3, 3]
    x, y, z = pc.unbind(-1)
    fx, fy = Ks[:, 0, 0, None], Ks[:, 1, 1, None]
    cx, cy = Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    in_front = z > near
    zs = torch.where(in_front, z, torch.ones_like(z))  # keeps culled entries finite (and their grads zero)
    # The affine approximation degrades far off-axis; like 3DGS/gsplat clamp the Jacobian's x/z, y/z.
    tan_x, tan_y = 0.5 * width / fx, 0.5 * height / fy
    ux = torch.clamp(x / zs, min=-(cx / fx + 0.3 * tan_x), max=(width - cx) / fx + 0.3 * tan_x)
    uy = torch.clamp(y / zs, min=-(cy / fy + 0.3 * tan_y), max=(height - cy) / fy + 0.3 * tan_y)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx / zs, zero, -fx * ux / zs, zero, fy / zs, -fy * uy / zs], dim=-1).reshape(
        zs.shape + (2, 3)
    )
    cov2 = J @ cov_c @ J.transpose(-1, -2)
    a = cov2[..., 0, 0] + options.eps2d
    b = cov2[..., 0, 1]
    c = cov2[..., 1, 1] + options.eps2d
    det = a * c - b * b
    det_s = torch.where(det > 0, det, torch.ones_like(det))
    conics = torch.stack([c / det_s, -b / det_s, a / det_s], dim=-1)
    means2d = torch.stack([fx * x / zs + cx, fy * y / zs + cy], dim=-1)

    with torch.no_grad():
        op = opacities.detach()[None].expand_as(z)
        if options.alpha_min > 0:
            # alpha = o exp(-sigma) >= alpha_min only inside sigma <= log(o / alpha_min): the
            # bounding box of that ellipse is exactly k sqrt(diag(cov)), k = sqrt(2 log(o / alpha_min)).
            k = torch.sqrt(2.0 * torch.log(op.clamp_min(1e-30) / options.alpha_min).clamp_min(0.0))
            keep_o = op >= options.alpha_min
        else:
            k = torch.full_like(op, math.inf)
            keep_o = op > 0
        radii = torch.stack(
            [k * torch.sqrt(a.detach().clamp_min(0)), k * torch.sqrt(c.detach().clamp_min(0))], -1
        )
        m = means2d.detach()
        on_image = (
            (m[..., 0] + radii[..., 0] > 0)
            & (m[..., 0] - radii[..., 0] < width)
            & (m[..., 1] + radii[..., 1] > 0)
            & (m[..., 1] - radii[..., 1] < height)
        )
        valid = in_front & (z < far) & (det > 0) & keep_o & on_image & torch.isfinite(m).all(-1)
    return Projection(means2d=means2d, conics=conics, depths=z, radii=radii, valid=valid)


class _CProject(torch.autograd.Function):
    """``project`` for one view with the C kernels; grads for means, quats, scales (cameras fixed)."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, viewmat, K, width, height, near, far, opts, lib):
        from . import cpu_kernels
        from .cpu_kernels import ptr

        means, quats, scales, opacities = (x.detach().contiguous() for x in (means, quats, scales, opacities))
        W = viewmat.detach().to(means.dtype).contiguous()
        Kc = K.detach().to(means.dtype).contiguous()
        n = means.shape[0]
        dt = means.dtype
        m2, cn, z = torch.empty(n, 2, dtype=dt), torch.empty(n, 3, dtype=dt), torch.empty(n, dtype=dt)
        radii, valid = torch.empty(n, 2, dtype=dt), torch.empty(n, dtype=torch.uint8)
        parts = _parts(n, cpu_kernels.get_threads())
        common = (
            ptr(means),
            ptr(quats),
            ptr(scales),
            ptr(opacities),
            ptr(W),
            ptr(Kc),
            width,
            height,
            near,
            far,
            opts.eps2d,
            opts.alpha_min,
            ptr(m2),
            ptr(cn),
            ptr(z),
            ptr(radii),
            ptr(valid),
        )
        _run_parts(lib.project_fwd, [(a, b, *common) for a, b in parts])
        ctx.save_for_backward(means, quats, scales, W, Kc, valid)
        ctx.geom = (width, height, opts, lib, parts)
        valid_b = valid.bool()
        ctx.mark_non_differentiable(radii, valid_b)
        return m2, cn, z, radii, valid_b

    @staticmethod
    def backward(ctx, g_m2, g_cn, g_z, _g_radii, _g_valid):
        from .cpu_kernels import ptr

        means, quats, scales, W, Kc, valid = ctx.saved_tensors
        width, height, opts, lib, parts = ctx.geom
        dt = means.dtype
        g_m2, g_cn, g_z = (
            torch.zeros(s, dtype=dt) if g is None else g.to(dt).contiguous()
            for g, s in (
                (g_m2, means.shape[:1] + (2,)),
                (g_cn, means.shape[:1] + (3,)),
                (g_z, means.shape[:1]),
            )
        )
        gm, gq, gs = torch.zeros_like(means), torch.zeros_like(quats), torch.zeros_like(scales)
        common = (
            ptr(means),
            ptr(quats),
            ptr(scales),
            ptr(W),
            ptr(Kc),
            width,
            height,
            opts.eps2d,
            ptr(valid),
            ptr(g_m2),
            ptr(g_cn),
            ptr(g_z),
            ptr(gm),
            ptr(gq),
            ptr(gs),
        )
        _run_parts(lib.project_bwd, [(a, b, *common) for a, b in parts])
        return gm, gq, gs, None, None, None, None, None, None, None, None, None


def _parts(n: int, k: int) -> list[tuple[int, int]]:
    k = max(1, min(k, n // 4096 or 1))
    cuts = [n * i // k for i in range(k + 1)]
    return [(a, b) for a, b in itertools.pairwise(cuts)]


def _run_parts(fn, jobs: list[tuple]) -> None:
    from .rasterize import _run

    _run(fn, jobs)


def project_c(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    viewmat: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    near: float,
    far: float,
    options: RasterOptions,
    lib,
) -> tuple[torch.Tensor, ...]:
    """One view: (means2d [N,2], conics [N,3], depths [N], radii [N,2], valid [N]) from the C kernels."""
    return _CProject.apply(
        means, quats, scales, opacities, viewmat, K, width, height, near, far, options, lib
    )
