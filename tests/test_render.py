"""Rasterizer tests: dense reference, finite differences (smoothed cut-offs), conventions, culling."""

from __future__ import annotations

import math

import pytest
import torch

from bim_align.render import SMOOTH_OPTIONS, render, render_dense, render_torch
from bim_align.render.projection import quat_to_rotmat

F64 = torch.float64


@pytest.fixture(autouse=True)
def _one_thread():
    """Single-threaded torch ops: on the shared 2-core machine OpenMP's 2 threads stall under load."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _scene(
    n: int,
    seed: int,
    dtype=F64,
    spread: float = 0.5,
    scale: tuple[float, float] = (0.05, 0.25),
    sh_k: int | None = None,
):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g, dtype=dtype) * spread + torch.tensor([0.0, 0.0, 4.0], dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    scales = torch.rand(n, 3, generator=g, dtype=dtype) * (scale[1] - scale[0]) + scale[0]
    opac = torch.rand(n, generator=g, dtype=dtype) * 0.85 + 0.1
    colors = (
        torch.rand(n, 3, generator=g, dtype=dtype)
        if sh_k is None
        else torch.randn(n, sh_k, 3, generator=g, dtype=dtype) * 0.3
    )
    return means, quats, scales, opac, colors


def _cams(c: int, dtype=F64, w: int = 40, h: int = 30):
    vms, Ks = [], []
    for i in range(c):
        ang = 0.15 * i
        R = torch.tensor(
            [[math.cos(ang), 0, -math.sin(ang)], [0, 1, 0], [math.sin(ang), 0, math.cos(ang)]], dtype=dtype
        )
        centre = torch.tensor([4 * math.sin(ang), 0.1 * i, 4 - 4 * math.cos(ang)], dtype=dtype)
        vm = torch.eye(4, dtype=dtype)
        vm[:3, :3] = R
        vm[:3, 3] = -R @ centre
        vms.append(vm)
        Ks.append(
            torch.tensor(
                [[0.9 * w, 0, w / 2 + 0.3 * i], [0, 0.9 * w, h / 2 - 0.2 * i], [0, 0, 1]], dtype=dtype
            )
        )
    return torch.stack(vms), torch.stack(Ks), w, h


def _weighted_loss(outs, seed: int):
    g = torch.Generator().manual_seed(seed)
    return sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in outs)


def _grads(fn, inputs, cams, seed=3, **kw):
    leaves = [x.clone().requires_grad_() for x in inputs]
    vm, K, w, h = cams
    bg = torch.tensor([[0.2, 0.5, 0.7]], dtype=inputs[0].dtype).expand(vm.shape[0], 3)
    outs = fn(*leaves, vm, K, w, h, backgrounds=bg, **kw)
    _weighted_loss(outs, seed).backward()
    return [o.detach() for o in outs], [x.grad for x in leaves]


@pytest.mark.parametrize("impl,tile", [("c", 4), ("c", 8), ("c", 16), ("tiles", 4), ("tiles", 16)])
def test_tiles_match_dense_reference_with_cutoffs(impl, tile):
    """Dense, overlapping scene (pixels terminate): images and every gradient equal the dense autograd."""
    scene = _scene(250, seed=1)
    cams = _cams(2, w=37, h=29)  # not a multiple of the tile: exercises the padding
    o_t, g_t = _grads(render_torch, scene, cams, tile_size=tile, chunk=16, impl=impl)
    o_d, g_d = _grads(render_dense, scene, cams)
    assert float(o_d[2].max()) > 0.9998  # some pixels hit the transmittance cut-off
    assert float((o_d[2] < 0.05).float().mean()) > 0.02  # and some see little: both regimes covered
    for a, b in zip(o_t, o_d):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    for name, a, b in zip(["means", "quats", "scales", "opacities", "colors"], g_t, g_d):
        assert float(b.abs().max()) > 0, name
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9 * float(b.abs().max()), msg=name)


def test_float32_tiles_match_dense():
    scene = _scene(300, seed=2, dtype=torch.float32)
    cams = _cams(1, dtype=torch.float32, w=64, h=48)
    with torch.no_grad():
        a = render_torch(*scene, *cams)
        b = render_dense(*scene, *cams)
    for x, y in zip(a, b):
        assert float((x - y).abs().max()) < 1e-4


def _fd_check(fn_of_params, params, eps=1e-6, rtol=1e-5):
    """Central finite differences of a scalar function against its autograd gradient."""
    leaves = [p.clone().requires_grad_() for p in params]
    fn_of_params(*leaves).backward()
    for i, p in enumerate(params):
        num = torch.zeros_like(p)
        flat = num.view(-1)
        for j in range(p.numel()):
            plus = [q.clone() for q in params]
            minus = [q.clone() for q in params]
            plus[i].view(-1)[j] += eps
            minus[i].view(-1)[j] -= eps
            with torch.no_grad():
                flat[j] = (fn_of_params(*plus) - fn_of_params(*minus)) / (2 * eps)
        ana = leaves[i].grad
        scale = float(num.abs().max())
        assert scale > 1e-6, f"input {i}: gradient vanishes, the check would be vacuous"
        err = float((ana - num).abs().max())
        assert err <= rtol * scale + 1e-9, f"input {i}: max |autograd - FD| = {err:.3g} (scale {scale:.3g})"


@pytest.mark.parametrize("sh_k", [None, 4])
def test_gradients_match_finite_differences(sh_k):
    """float64, cut-offs smoothed (SMOOTH_OPTIONS): d/d means, quats, scales, opacities, colours (RGB, SH)."""
    scene = _scene(5, seed=4, spread=0.3, scale=(0.1, 0.3), sh_k=sh_k)
    scene = scene[:3] + (scene[3] * 0.7,) + scene[4:]  # opacities well below the 0.99 clamp
    vm, K, w, h = _cams(2, w=12, h=10)
    bg = torch.tensor([[0.1, 0.2, 0.3]], dtype=F64).expand(2, 3)

    def loss(*p):
        return _weighted_loss(
            render_torch(*p, vm, K, w, h, backgrounds=bg, options=SMOOTH_OPTIONS, tile_size=4, chunk=2),
            seed=7,
        )

    _fd_check(loss, list(scene))


def _quat_mul(a, b):
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def test_sim3_gradient_through_frozen_gaussians():
    """A Sim(3) (log s, q, t) applied to frozen Gaussians (means, rotations, scales): FD vs autograd."""
    means, quats, scales, opac, colors = _scene(6, seed=5, spread=0.3, scale=(0.1, 0.3))
    opac = opac * 0.7
    vm, K, w, h = _cams(2, w=12, h=10)
    log_s = torch.tensor([0.05], dtype=F64)
    q = torch.tensor([0.99, 0.05, -0.03, 0.08], dtype=F64)
    t = torch.tensor([0.02, -0.05, 0.1], dtype=F64)

    def loss(log_s, q, t):
        R = quat_to_rotmat(q)
        s = torch.exp(log_s)
        m = s * means @ R.T + t
        qs = _quat_mul(q / q.norm(), quats / quats.norm(dim=-1, keepdim=True))
        outs = render_torch(m, qs, scales * s, opac, colors, vm, K, w, h, options=SMOOTH_OPTIONS, tile_size=4)
        return _weighted_loss(outs, seed=11)

    _fd_check(loss, [log_s, q, t])


def test_pixel_centre_convention():
    """A Gaussian projecting to (10.5, 20.5) peaks at pixel column 10, row 20, symmetrically."""
    K = torch.tensor([[[50.0, 0, 10.5], [0, 50.0, 20.5], [0, 0, 1]]])
    vm = torch.eye(4)[None]
    means = torch.tensor([[0.0, 0.0, 5.0]])
    _rgb, inv_depth, alpha = render(
        means,
        torch.tensor([[1.0, 0, 0, 0]]),
        torch.full((1, 3), 0.08),
        torch.tensor([0.9]),
        torch.ones(1, 3),
        vm,
        K,
        32,
        40,
        backend="torch",
    )
    a = alpha[0]
    assert divmod(int(a.argmax()), 32) == (20, 10)
    torch.testing.assert_close(a[20, 9], a[20, 11])
    torch.testing.assert_close(a[19, 10], a[21, 10])
    # Peak alpha is the opacity itself (sigma = 0 at the pixel centre).
    assert abs(float(a[20, 10]) - 0.9) < 1e-6
    # inv_depth is normalised by alpha: the mean's 1/z wherever anything is seen.
    seen = a > 0
    torch.testing.assert_close(inv_depth[0][seen], torch.full_like(inv_depth[0][seen], 0.2))
    assert float(inv_depth[0][~seen].abs().max()) == 0.0
    # Footprint: projected std-dev sqrt((50 * 0.08 / 5)^2 + 0.3) px -> alpha at one pixel offset.
    var = (50 * 0.08 / 5) ** 2 + 0.3
    assert abs(float(a[20, 11]) - 0.9 * math.exp(-0.5 / var)) < 1e-6


def test_near_plane_culling():
    """Gaussians behind the near plane (or the camera) contribute nothing; in front they do."""
    K = torch.tensor([[[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]]])
    vm = torch.eye(4)[None]
    q = torch.tensor([[1.0, 0, 0, 0]])
    s = torch.full((1, 3), 0.002)
    for z, near, seen in [(0.05, 0.01, True), (0.005, 0.01, False), (-1.0, 0.01, False), (0.5, 1.0, False)]:
        _, _, alpha = render(
            torch.tensor([[0.0, 0.0, z]]),
            q,
            s,
            torch.tensor([0.9]),
            torch.ones(1, 3),
            vm,
            K,
            32,
            24,
            backend="torch",
            near=near,
        )
        assert (float(alpha.max()) > 0.5) == seen, (z, near)


def test_batched_views_equal_single_views():
    scene = _scene(120, seed=6, dtype=torch.float32)
    vm, K, w, h = _cams(3, dtype=torch.float32)
    bg = torch.rand(3, 3, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        batched = render(*scene, vm, K, w, h, backgrounds=bg, backend="torch")
        for c in range(3):
            single = render(
                *scene, vm[c : c + 1], K[c : c + 1], w, h, backgrounds=bg[c : c + 1], backend="torch"
            )
            for b, s in zip(batched, single):
                torch.testing.assert_close(b[c : c + 1], s, rtol=0, atol=0)


def test_sh_degree0_equals_rgb():
    """Degree-0 SH c0 renders as RGB C0 * c0 + 0.5 (the 3DGS convention)."""
    means, quats, scales, opac, rgb = _scene(50, seed=8, dtype=torch.float32)
    sh = torch.zeros(50, 4, 3)
    sh[:, 0] = (rgb - 0.5) / 0.28209479177387814
    sh[:, 1:] = torch.randn(50, 3, 3)
    cams = _cams(1, dtype=torch.float32)
    with torch.no_grad():
        a = render(means, quats, scales, opac, rgb, *cams, backend="torch")
        b = render(means, quats, scales, opac, sh, *cams, sh_degree=0, backend="torch")
        c = render(means, quats, scales, opac, sh, *cams, backend="torch")
    torch.testing.assert_close(a[0], b[0], rtol=1e-5, atol=1e-5)
    assert float((a[0] - c[0]).abs().max()) > 1e-2  # degree 1 (from K = 4) does change the image


def test_bad_shapes_are_reported():
    means, quats, scales, opac, rgb = _scene(4, seed=0, dtype=torch.float32)
    with pytest.raises(ValueError, match="quats"):
        render(means, quats[:, :3], scales, opac, rgb, *_cams(1, dtype=torch.float32), backend="torch")


def test_building_scene_c_kernels_match_dense():
    """The realistic workload (flat splats on a box, two facades deep, float32) against the dense reference."""
    from bim_align.render.demo_scene import building_gaussians, drone_camera

    scene = building_gaussians(2000, seed=2)
    vm, K = drone_camera(48, 36)
    vm, K = vm[None], K[None]
    o_c, g_c = _grads(render_torch, scene, (vm, K, 48, 36), impl="c")
    o_d, g_d = _grads(render_dense, scene, (vm, K, 48, 36))
    assert float((o_d[2] > 0.999).float().mean()) > 0.1  # opaque facade pixels exist
    for a, b in zip(o_c, o_d):
        assert float((a - b).abs().max()) < 2e-4
    for name, a, b in zip(["means", "quats", "scales", "opacities", "colors"], g_c, g_d):
        scale = float(b.abs().max())
        assert scale > 0, name
        assert float((a - b).abs().max()) < 2e-3 * scale, name


def test_camera_gradients_use_the_autograd_projection():
    """With viewmats requiring grad the C projection (no camera grads) steps aside; grads match FD."""
    scene = _scene(6, seed=9, spread=0.3, scale=(0.1, 0.3))
    vm, K, w, h = _cams(1, w=12, h=10)
    twist = torch.tensor([0.01, -0.02, 0.03], dtype=F64)

    def loss(tw):
        v = vm.clone()
        v = v.index_put((torch.tensor([0]), torch.tensor([0]), torch.tensor([3])), v[0, 0, 3] + tw[0:1])
        v = v.index_put((torch.tensor([0]), torch.tensor([1]), torch.tensor([3])), v[0, 1, 3] + tw[1:2])
        v = v.index_put((torch.tensor([0]), torch.tensor([2]), torch.tensor([3])), v[0, 2, 3] + tw[2:3])
        return _weighted_loss(render_torch(*scene, v, K, w, h, options=SMOOTH_OPTIONS), seed=5)

    _fd_check(loss, [twist])


def test_fallback_without_c_kernels(monkeypatch):
    """BIM_ALIGN_NO_CKERNELS (or no compiler) -> the pure-torch compositor, same image."""
    from bim_align.render import cpu_kernels

    scene = _scene(80, seed=10, dtype=torch.float32)
    cams = _cams(1, dtype=torch.float32)
    with torch.no_grad():
        a = render_torch(*scene, *cams)
        monkeypatch.setenv("BIM_ALIGN_NO_CKERNELS", "1")
        assert cpu_kernels.load(torch.float32) is None or cpu_kernels._libs  # cached libs stay loaded
        b = render_torch(*scene, *cams, impl="tiles")
    for x, y in zip(a, b):
        assert float((x - y).abs().max()) < 1e-5


def test_worker_threads_give_identical_images():
    from bim_align.render import cpu_kernels

    scene = _scene(400, seed=12, dtype=torch.float32)
    cams = _cams(2, dtype=torch.float32, w=64, h=48)
    before = cpu_kernels.get_threads()
    try:
        leaves1 = [x.clone().requires_grad_() for x in scene]
        cpu_kernels.set_threads(1)
        o1 = render_torch(*leaves1, *cams)
        _weighted_loss(o1, 1).backward()
        leaves2 = [x.clone().requires_grad_() for x in scene]
        cpu_kernels.set_threads(2)
        o2 = render_torch(*leaves2, *cams)
        _weighted_loss(o2, 1).backward()
    finally:
        cpu_kernels.set_threads(before)
    for a, b in zip(o1, o2):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    for a, b in zip(leaves1, leaves2):  # per-thread gradient buffers sum in another order
        torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-5 * float(b.grad.abs().max()))


def test_backend_resolution_on_cpu():
    from bim_align.render import resolve_backend

    assert resolve_backend("auto", "cpu") == "torch"
    assert resolve_backend("torch", "cpu") == "torch"
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="gsplat"):
            resolve_backend("gsplat", "cpu")
    with pytest.raises(ValueError, match="backend"):
        resolve_backend("vulkan", "cpu")  # type: ignore[arg-type]


@pytest.mark.parametrize("impl", ["c", "tiles"])
def test_empty_scene_renders_background(impl):
    e = torch.zeros
    bg = torch.tensor([[0.2, 0.3, 0.4]])
    K = torch.tensor([[[10.0, 0, 5], [0, 10.0, 4], [0, 0, 1]]])
    rgb, inv_depth, alpha = render_torch(
        e(0, 3), e(0, 4), e(0, 3), e(0), e(0, 3), torch.eye(4)[None], K, 10, 8, backgrounds=bg, impl=impl
    )
    assert rgb.shape == (1, 8, 10, 3)
    assert float((rgb - bg[0]).abs().max()) == 0.0
    assert float(alpha.abs().max()) == 0.0 and float(inv_depth.abs().max()) == 0.0


def test_render_in_forked_child_after_parent_used_the_pool():
    """Process pools fork: the child must not wait on the parent's (absent) worker threads."""
    import multiprocessing as mp

    from bim_align.render import cpu_kernels

    scene = _scene(300, seed=13, dtype=torch.float32)
    cams = _cams(1, dtype=torch.float32, w=64, h=48)
    before = cpu_kernels.get_threads()
    cpu_kernels.set_threads(2)
    try:
        with torch.no_grad():
            ref = render_torch(*scene, *cams)[2].sum().item()
        ctx = mp.get_context("fork")
        with ctx.Pool(1) as p:
            got = p.apply_async(_child_alpha_sum, (scene, cams)).get(timeout=60)
    finally:
        cpu_kernels.set_threads(before)
    assert abs(got - ref) < 1e-3 * abs(ref)


def _child_alpha_sum(scene, cams):
    with torch.no_grad():
        return render_torch(*scene, *cams)[2].sum().item()
