"""Parity of the gsplat backend (CUDA) with the torch backend: images and gradients.

Skipped without a CUDA GPU (tests/conftest.py) or without gsplat. Tolerances: the two
rasterizers differ by design only in gsplat's alpha clamp (0.999 vs our 0.99) and float32
summation order, which shows at fully opaque pixels; we therefore compare on a scene of
moderate opacity where neither clamp is hit, and state:
images max |diff| < 2e-3 (mean < 1e-4), inverse depth relative diff < 1e-3 where alpha > 0.05,
gradients: cosine similarity > 0.999 and relative L2 error < 2e-2 for every input.
"""

from __future__ import annotations

import math

import pytest
import torch

from bim_align.render import render, render_gsplat, render_torch

pytestmark = pytest.mark.cuda


def _scene(n: int, device: str, sh: bool):
    g = torch.Generator().manual_seed(0)
    means = torch.randn(n, 3, generator=g) * 0.6 + torch.tensor([0.0, 0.0, 4.0])
    quats = torch.randn(n, 4, generator=g)
    scales = torch.rand(n, 3, generator=g) * 0.08 + 0.02
    opac = torch.rand(n, generator=g) * 0.5 + 0.1  # below both alpha clamps
    colors = torch.randn(n, 9, 3, generator=g) * 0.3 if sh else torch.rand(n, 3, generator=g)
    return [x.to(device) for x in (means, quats, scales, opac, colors)]


def _cams(device: str, c: int = 2, w: int = 96, h: int = 72):
    vms, Ks = [], []
    for i in range(c):
        a = 0.2 * i
        R = torch.tensor([[math.cos(a), 0, -math.sin(a)], [0, 1, 0], [math.sin(a), 0, math.cos(a)]])
        centre = torch.tensor([4 * math.sin(a), 0.0, 4 - 4 * math.cos(a)])
        vm = torch.eye(4)
        vm[:3, :3] = R
        vm[:3, 3] = -R @ centre
        vms.append(vm)
        Ks.append(torch.tensor([[80.0, 0, w / 2], [0, 80.0, h / 2], [0, 0, 1]]))
    return torch.stack(vms).to(device), torch.stack(Ks).to(device), w, h


def _run(fn, scene, cams, **kw):
    leaves = [x.clone().requires_grad_() for x in scene]
    bg = torch.tensor([[0.1, 0.2, 0.3]], device=scene[0].device).expand(cams[0].shape[0], 3)
    outs = fn(*leaves, *cams, backgrounds=bg, **kw)
    g = torch.Generator(device=scene[0].device).manual_seed(1)
    sum((o * torch.rand(o.shape, generator=g, device=o.device)).sum() for o in outs).backward()
    return [o.detach() for o in outs], [x.grad for x in leaves]


@pytest.mark.parametrize("sh", [False, True])
def test_gsplat_matches_torch_backend(sh):
    pytest.importorskip("gsplat")
    scene = _scene(3000, "cuda", sh)
    cams = _cams("cuda")
    o_g, g_g = _run(render_gsplat, scene, cams)
    # The torch backend on the same GPU tensors (its pure-torch compositor runs on any device).
    o_t, g_t = _run(render_torch, scene, cams)
    rgb_d = (o_g[0] - o_t[0]).abs()
    assert float(rgb_d.max()) < 2e-3 and float(rgb_d.mean()) < 1e-4
    a_d = (o_g[2] - o_t[2]).abs()
    assert float(a_d.max()) < 2e-3
    seen = o_t[2] > 0.05
    rel = ((o_g[1] - o_t[1]).abs() / o_t[1].abs().clamp_min(1e-6))[seen]
    assert float(rel.max()) < 1e-3
    for name, a, b in zip(["means", "quats", "scales", "opacities", "colors"], g_g, g_t):
        a, b = a.flatten().double(), b.flatten().double()
        cos = float(a @ b / (a.norm() * b.norm()))
        rel_l2 = float((a - b).norm() / b.norm())
        assert cos > 0.999 and rel_l2 < 2e-2, (name, cos, rel_l2)


def test_auto_backend_picks_gsplat_on_cuda():
    pytest.importorskip("gsplat")
    from bim_align.render import resolve_backend

    assert resolve_backend("auto", "cuda") == "gsplat"
    scene = _scene(500, "cuda", False)
    rgb, inv_depth, alpha = render(*scene, *_cams("cuda"))
    assert rgb.shape == (2, 72, 96, 3) and inv_depth.shape == alpha.shape == (2, 72, 96)
