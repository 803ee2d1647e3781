"""Real spherical harmonics up to degree 3, in the 3DGS/gsplat basis and sign convention."""

from __future__ import annotations

import math

import torch

_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (
    -0.5900435899266435,
    2.890611442640554,
    -0.4570457994644658,
    0.3731763325901154,
    -0.4570457994644658,
    1.445305721320277,
    -0.5900435899266435,
)


def sh_degree_from_coeffs(k: int) -> int:
    """Largest degree whose (d+1)^2 coefficients fit in ``k``."""
    d = math.isqrt(k) - 1
    if d < 0 or d > 3:
        raise ValueError(f"SH colours need 1..16 coefficients per channel, got {k}")
    return d


def eval_sh(degree: int, coeffs: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
    """Evaluate SH ``coeffs`` [..., K, 3] along ``dirs`` [..., 3] (need not be unit) -> [..., 3].

    Returns the raw SH value; the renderer adds 0.5 and clamps at 0 as 3DGS does.
    """
    if (degree + 1) ** 2 > coeffs.shape[-2]:
        raise ValueError(f"sh_degree {degree} needs {(degree + 1) ** 2} coefficients, got {coeffs.shape[-2]}")
    out = _C0 * coeffs[..., 0, :]
    if degree == 0:
        return out
    d = dirs / dirs.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    x, y, z = d[..., 0:1], d[..., 1:2], d[..., 2:3]
    out = out - _C1 * y * coeffs[..., 1, :] + _C1 * z * coeffs[..., 2, :] - _C1 * x * coeffs[..., 3, :]
    if degree == 1:
        return out
    xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
    out = (
        out
        + _C2[0] * xy * coeffs[..., 4, :]
        + _C2[1] * yz * coeffs[..., 5, :]
        + _C2[2] * (2.0 * zz - xx - yy) * coeffs[..., 6, :]
        + _C2[3] * xz * coeffs[..., 7, :]
        + _C2[4] * (xx - yy) * coeffs[..., 8, :]
    )
    if degree == 2:
        return out
    return (
        out
        + _C3[0] * y * (3.0 * xx - yy) * coeffs[..., 9, :]
        + _C3[1] * xy * z * coeffs[..., 10, :]
        + _C3[2] * y * (4.0 * zz - xx - yy) * coeffs[..., 11, :]
        + _C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * coeffs[..., 12, :]
        + _C3[4] * x * (4.0 * zz - xx - yy) * coeffs[..., 13, :]
        + _C3[5] * z * (xx - yy) * coeffs[..., 14, :]
        + _C3[6] * x * (xx - 3.0 * yy) * coeffs[..., 15, :]
    )
