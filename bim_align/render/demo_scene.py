"""A box building covered with surface Gaussians and an oblique drone-like camera looking at it.

Used by benchmarks/render.py and the tests as a realistic workload: flat splats (normal scale a
tenth of the tangent one) spaced as the BIM sampler would space them, several facades overlapping
in depth, most pixels reaching full opacity.
"""

from __future__ import annotations

import math

import torch

from bim_align.geometry import look_at


def _rotation_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [N,3,3] -> wxyz quaternions [N,4] (Shepperd's branch-free-enough form)."""
    m = R
    w = torch.sqrt(torch.clamp(1 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2], min=1e-12)) / 2
    x = torch.sqrt(torch.clamp(1 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], min=0)) / 2
    y = torch.sqrt(torch.clamp(1 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], min=0)) / 2
    z = torch.sqrt(torch.clamp(1 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2], min=0)) / 2
    x = torch.copysign(x, m[:, 2, 1] - m[:, 1, 2])
    y = torch.copysign(y, m[:, 0, 2] - m[:, 2, 0])
    z = torch.copysign(z, m[:, 1, 0] - m[:, 0, 1])
    return torch.stack([w, x, y, z], -1)


def building_gaussians(
    n: int,
    seed: int = 0,
    size: tuple[float, float, float] = (24.0, 14.0, 10.0),
    opacity: float = 0.8,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``n`` Gaussians on the 4 walls and the roof of a box (metres, Z-up, base centred at the origin).

    Returns (means [n,3], quats [n,4] wxyz, scales [n,3], opacities [n], colors [n,3]).
    """
    g = torch.Generator().manual_seed(seed)
    sx, sy, sz = size
    # Faces as (centre, u axis, v axis, normal, u length, v length).
    faces = [
        ((0, -sy / 2, sz / 2), (1, 0, 0), (0, 0, 1), (0, -1, 0), sx, sz),
        ((0, sy / 2, sz / 2), (1, 0, 0), (0, 0, 1), (0, 1, 0), sx, sz),
        ((-sx / 2, 0, sz / 2), (0, 1, 0), (0, 0, 1), (-1, 0, 0), sy, sz),
        ((sx / 2, 0, sz / 2), (0, 1, 0), (0, 0, 1), (1, 0, 0), sy, sz),
        ((0, 0, sz), (1, 0, 0), (0, 1, 0), (0, 0, 1), sx, sy),
    ]
    areas = torch.tensor([f[4] * f[5] for f in faces], dtype=torch.float64)
    face = torch.multinomial(areas / areas.sum(), n, replacement=True, generator=g)
    c, u, v, nrm, lu, lv = (torch.tensor([f[i] for f in faces], dtype=torch.float64) for i in range(6))
    ru = torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    rv = torch.rand(n, generator=g, dtype=torch.float64) - 0.5
    means = c[face] + ru[:, None] * lu[face, None] * u[face] + rv[:, None] * lv[face, None] * v[face]
    spacing = math.sqrt(float(areas.sum()) / n)
    # Random in-plane rotation; the splat's third axis is the face normal.
    ang = torch.rand(n, generator=g, dtype=torch.float64) * 2 * math.pi
    a1 = torch.cos(ang)[:, None] * u[face] + torch.sin(ang)[:, None] * v[face]
    a2 = torch.cross(nrm[face], a1, dim=-1)
    R = torch.stack([a1, a2, nrm[face]], -1)  # columns are the splat axes
    quats = _rotation_to_quat(R)
    scales = torch.tensor([0.6 * spacing, 0.6 * spacing, 0.06 * spacing], dtype=torch.float64).expand(n, 3)
    colors = torch.rand(n, 3, generator=g, dtype=torch.float64) * 0.6 + 0.2
    opac = torch.full((n,), opacity, dtype=torch.float64)
    return tuple(x.to(dtype).contiguous() for x in (means, quats, scales, opac, colors))  # type: ignore[return-value]


def drone_camera(
    width: int,
    height: int,
    azimuth_deg: float = 30.0,
    elevation_deg: float = 30.0,
    distance: float = 38.0,
    hfov_deg: float = 60.0,
    dtype: torch.dtype = torch.float32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(viewmat [4,4], K [3,3]) of an oblique view of ``building_gaussians``' default box."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    target = (0.0, 0.0, 4.0)
    centre = (
        target[0] + distance * math.cos(el) * math.sin(az),
        target[1] - distance * math.cos(el) * math.cos(az),
        target[2] + distance * math.sin(el),
    )
    f = 0.5 * width / math.tan(math.radians(hfov_deg) / 2)
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1]], dtype=dtype)
    return torch.as_tensor(look_at(centre, target), dtype=dtype), K
