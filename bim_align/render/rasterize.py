"""Tile-based front-to-back compositing of 2D splats, with a hand-written backward.

Work is organised as (tile, depth-ordered splat) pairs: each splat is binned into the tiles its
alpha >= alpha_min box touches, pairs are sorted by (tile, depth), and tiles are processed in
rounds of ``chunk`` splats each. Per round, every active tile evaluates its splats' quadratic form
on its pixels as one matrix product against a fixed per-tile basis (x^2, y^2, xy, x, y, 1),
composites with transmittance from ``cumsum(log(1 - alpha))`` and carries transmittance to the
next round. Tiles whose list is exhausted or whose pixels all terminated retire. The backward
replays the same rounds front to back (same ops, so the same alphas and masks), using the final
colour to get the "everything behind" sums, so nothing per pair is kept between the passes.

The second half (``composite_c``) runs the same algorithm per pixel in C (``_kernels.c``): binning
with a radix depth sort, then per tile and pixel a walk through the depth-sorted list with exact
early termination, and a backward that replays it front to back. It is what the CPU path uses;
the torch version serves other devices and machines without a C compiler.
"""

from __future__ import annotations

import ctypes
import itertools
from dataclasses import dataclass

import torch

from .options import RasterOptions

# Cap on elements of one [tiles, chunk, pixels] block: bounds peak memory at large resolutions.
_MAX_BLOCK = 1 << 22


@dataclass
class Binning:
    """Pairs of (tile, splat) sorted by tile then depth, for one view."""

    tile: int
    ntx: int
    nty: int
    pair_splat: torch.Tensor
    """[Np] splat index of each pair (long)."""
    tile_start: torch.Tensor
    """[ntiles] first pair of each tile (long)."""
    tile_count: torch.Tensor
    """[ntiles] number of pairs of each tile (long)."""


def auto_tile_size(width: int, height: int, impl: str = "tiles") -> int:
    """Small tiles at small resolutions: fewer (tile, splat) pairs whose pixels mostly miss the splat.

    The C kernels pay little per pair, so they keep small tiles longer (measured on the building
    scene: 4 best up to 320x240, 4 and 8 equal at 640x480 where 8 halves the pairs)."""
    px = width * height
    if impl == "c":
        return 4 if px <= 400 * 300 else 8
    if px <= 200 * 150:
        return 4
    if px <= 400 * 300:
        return 8
    return 16


def bin_splats(
    means2d: torch.Tensor, radii: torch.Tensor, depths: torch.Tensor, width: int, height: int, tile: int
) -> Binning:
    """Bin splats (already culled) into tiles by their per-axis alpha_min boxes; sort by tile, depth."""
    dev = means2d.device
    ntx, nty = -(-width // tile), -(-height // tile)
    m = means2d.detach()
    # Pixel (i, j) has its centre at (i + 0.5, j + 0.5): a pixel is touched if its centre is in the box.
    lo = ((m - radii - 0.5) / tile).floor()
    hi = ((m + radii - 0.5) / tile).floor()
    lim = torch.tensor([ntx - 1, nty - 1], device=dev, dtype=m.dtype)
    lo = torch.minimum(torch.clamp(lo, min=0.0), lim).long()
    hi = torch.minimum(torch.clamp(hi, min=-1.0), lim).long()
    span = (hi - lo + 1).clamp_min(0)
    counts = span[:, 0] * span[:, 1]
    order = torch.argsort(depths.detach())
    counts_o = counts[order]
    ends = torch.cumsum(counts_o, 0)
    n_pairs = int(ends[-1]) if ends.numel() else 0
    # Expand splat -> its pairs with searchsorted (repeat_interleave and bincount fall onto a slow
    # multi-threaded path when another process holds a core).
    pair = torch.arange(n_pairs, device=dev)
    rank = torch.searchsorted(ends, pair, right=True)
    splat = order[rank]
    k = pair - (ends - counts_o)[rank]
    wx = span[splat, 0]
    tx = lo[splat, 0] + k % wx
    ty = lo[splat, 1] + k // wx
    tile_id = ty * ntx + tx
    # Pairs were generated in depth order; a stable sort by tile keeps that order inside each tile.
    tile_id, perm = torch.sort(tile_id, stable=True)
    pair_splat = splat[perm]
    bounds = torch.searchsorted(tile_id, torch.arange(ntx * nty + 1, device=dev))
    tile_start = bounds[:-1]
    tile_count = bounds[1:] - tile_start
    return Binning(tile, ntx, nty, pair_splat, tile_start, tile_count)


def _basis(tile: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """[6, P] monomials (x^2, y^2, xy, x, y, 1) of the pixel centres relative to the tile centre."""
    r = torch.arange(tile, dtype=dtype, device=device) + 0.5 - tile / 2
    y, x = torch.meshgrid(r, r, indexing="ij")
    x, y = x.reshape(-1), y.reshape(-1)
    return torch.stack([x * x, y * y, x * y, x, y, torch.ones_like(x)])


def _tile_centres(b: Binning, tiles: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    tx = (tiles % b.ntx).to(dtype)
    ty = (tiles // b.ntx).to(dtype)
    return torch.stack([tx, ty], -1) * b.tile + b.tile / 2


def _pairs(b: Binning, tiles: torch.Tensor, r: int, chunk: int, n_pairs: int):
    """Splat indices [A, B] of round ``r`` for ``tiles`` and a float validity mask."""
    ar = torch.arange(chunk, device=tiles.device)
    idx = b.tile_start[tiles, None] + r * chunk + ar
    valid = idx < (b.tile_start + b.tile_count)[tiles, None]
    return b.pair_splat[idx.clamp(max=n_pairs - 1)], valid


def _quad(mu: torch.Tensor, conic: torch.Tensor) -> torch.Tensor:
    """Coefficients [..., 6] of -sigma on the basis, from local centres [..., 2] and conics [..., 3]."""
    a, b, c = conic.unbind(-1)
    mx, my = mu.unbind(-1)
    ax_by = a * mx + b * my
    bx_cy = b * mx + c * my
    return torch.stack([-0.5 * a, -0.5 * c, -b, ax_by, bx_cy, -0.5 * (ax_by * mx + bx_cy * my)], -1)


class _Round:
    """Alphas, weights and the transmittance update of one round; shared by forward and backward."""

    __slots__ = ("alpha", "keep", "log1m", "oG", "t_excl", "t_incl", "w")

    def __init__(
        self,
        neg_q: torch.Tensor,
        o: torch.Tensor,
        basis: torch.Tensor,
        base: torch.Tensor,
        opts: RasterOptions,
    ) -> None:
        A, B = o.shape
        P = basis.shape[1]
        g = torch.mm(neg_q.reshape(A * B, 6), basis).reshape(A, B, P)
        g.clamp_(min=-opts.sigma_max, max=0.0).exp_()  # G = exp(-sigma)
        oG = g.mul_(o[:, :, None])
        alpha = torch.clamp(oG, max=opts.alpha_max)
        if opts.alpha_min > 0:
            alpha = torch.nn.functional.threshold(alpha, opts.alpha_min, 0.0)
        log1m = torch.neg(alpha).log1p_()
        cs = torch.cumsum(log1m, 1)
        t_incl = torch.exp(cs).mul_(base[:, None, :])
        t_excl = torch.exp(cs.sub_(log1m)).mul_(base[:, None, :])
        w = alpha * t_excl
        if opts.t_min > 0:
            keep = (t_incl >= opts.t_min).to(alpha.dtype)
            w.mul_(keep)
        else:
            keep = None
        self.alpha, self.oG, self.t_incl, self.t_excl, self.w, self.keep, self.log1m = (
            alpha,
            oG,
            t_incl,
            t_excl,
            w,
            keep,
            log1m,
        )

    def advance(
        self, log_t: torch.Tensor, live: torch.Tensor, opts: RasterOptions
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-transmittance after the kept splats, and which pixels are still live.

        Carrying log T (not T) keeps alpha = -expm1(log T) exact when it is tiny.
        """
        if self.keep is None:
            return log_t + self.log1m.sum(1), live
        log_t = log_t + (self.log1m * self.keep).sum(1)
        live = live * (self.t_incl[:, -1, :] >= opts.t_min).to(live.dtype)
        return log_t, live


def _slices(n: int, per: int):
    for s in range(0, n, per):
        yield s, min(n, s + per)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means2d, conics, opac, feats, binning: Binning, opts: RasterOptions, chunk: int):
        b = binning
        dev, dt = means2d.device, means2d.dtype
        T = b.tile
        P = T * T
        D = feats.shape[1]
        ntiles = b.ntx * b.nty
        n_pairs = int(b.pair_splat.numel())
        basis = _basis(T, dt, dev)
        out = torch.zeros(ntiles, P, D, dtype=dt, device=dev)
        log_t_final = torch.zeros(ntiles, P, dtype=dt, device=dev)
        n_rounds = torch.zeros(ntiles, dtype=torch.long, device=dev)
        active = torch.nonzero(b.tile_count > 0)[:, 0]
        if active.numel():
            active = active[torch.argsort(b.tile_count[active], descending=True)]
        tc = torch.zeros(active.numel(), P, dtype=dt, device=dev)  # log transmittance
        live = torch.ones_like(tc)
        acc = torch.zeros(active.numel(), P, D, dtype=dt, device=dev)
        centres_all = _tile_centres(b, torch.arange(ntiles, device=dev), dt)
        per = max(1, _MAX_BLOCK // (chunk * P))
        r = 0
        while active.numel():
            for s0, s1 in _slices(active.numel(), per):
                tiles = active[s0:s1]
                sid, valid = _pairs(b, tiles, r, chunk, n_pairs)
                mu = means2d[sid] - centres_all[tiles][:, None, :]
                neg_q = _quad(mu, conics[sid])
                o = opac[sid] * valid.to(dt)
                rd = _Round(neg_q, o, basis, torch.exp(tc[s0:s1]) * live[s0:s1], opts)
                acc[s0:s1] += torch.bmm(rd.w.transpose(1, 2), feats[sid])
                tc[s0:s1], live[s0:s1] = rd.advance(tc[s0:s1], live[s0:s1], opts)
            n_rounds[active] = r + 1
            r += 1
            finished = b.tile_count[active] <= r * chunk
            if opts.t_min > 0:
                finished |= live.amax(1) <= 0
            if bool(finished.any()):
                fin = active[finished]
                out[fin] = acc[finished]
                log_t_final[fin] = tc[finished]
                left = ~finished
                active, tc, live, acc = active[left], tc[left], live[left], acc[left]
        ctx.binning, ctx.opts, ctx.chunk = binning, opts, chunk
        t_final = torch.exp(log_t_final)
        ctx.save_for_backward(means2d, conics, opac, feats, out, t_final, n_rounds)
        return out, -torch.expm1(log_t_final)

    @staticmethod
    def backward(ctx, g_out, g_alpha):
        means2d, conics, opac, feats, out, t_final, n_rounds = ctx.saved_tensors
        b, opts, chunk = ctx.binning, ctx.opts, ctx.chunk
        dev, dt = means2d.device, means2d.dtype
        T = b.tile
        P = T * T
        n_pairs = int(b.pair_splat.numel())
        basis = _basis(T, dt, dev)
        basis_t = basis.t().contiguous()
        g_out = torch.zeros_like(out) if g_out is None else g_out.contiguous()
        g_alpha = torch.zeros_like(t_final) if g_alpha is None else g_alpha
        gm = torch.zeros_like(means2d)
        gc = torch.zeros_like(conics)
        go = torch.zeros_like(opac)
        gf = torch.zeros_like(feats)
        order = torch.argsort(n_rounds, descending=True)
        nr_sorted = n_rounds[order]
        n_act = int((nr_sorted > 0).sum())
        order = order[:n_act]
        nr_sorted = nr_sorted[:n_act]
        centres = _tile_centres(b, order, dt)
        g_o = g_out[order]  # [A, P, D]
        g_o_t = g_o.transpose(1, 2).contiguous()  # [A, D, P]
        total = (out[order] * g_o).sum(-1)  # colour . grad over everything composited
        # A = 1 - T_final, so dA/dalpha_i = T_final / (1 - alpha_i): folded into the "behind" sum.
        behind0 = total - g_alpha[order] * t_final[order]
        tc = torch.zeros(n_act, P, dtype=dt, device=dev)  # log transmittance, as in forward
        live = torch.ones_like(tc)
        prefix = torch.zeros_like(tc)
        per = max(1, _MAX_BLOCK // (chunk * P))
        r = 0
        while True:
            n = int((nr_sorted > r).sum())
            if n == 0:
                break
            for s0, s1 in _slices(n, per):
                tiles = order[s0:s1]
                sid, valid = _pairs(b, tiles, r, chunk, n_pairs)
                mu = means2d[sid] - centres[s0:s1][:, None, :]
                cn = conics[sid]
                neg_q = _quad(mu, cn)
                o = opac[sid] * valid.to(dt)
                rd = _Round(neg_q, o, basis, torch.exp(tc[s0:s1]) * live[s0:s1], opts)
                f = feats[sid]
                cg = torch.bmm(f, g_o_t[s0:s1])  # [A, B, P]: colour_i . dL/dC
                wcg = rd.w * cg
                pre = torch.cumsum(wcg, 1).add_(prefix[s0:s1, None, :])
                # dL/dalpha_i = T_i c_i.g - (sum_{j>i} w_j c_j.g - gA T_final) / (1 - alpha_i)
                behind = (behind0[s0:s1, None, :] - pre).div_(torch.neg(rd.alpha).add_(1.0))
                d_alpha = cg.mul_(rd.t_excl).sub_(behind)
                if rd.keep is not None:
                    d_alpha.mul_(rd.keep)
                # alpha = clamp(o G) above alpha_min: d alpha / d(-sigma) = o G where unclamped.
                live_mask = rd.oG < opts.alpha_max
                if opts.alpha_min > 0:
                    live_mask &= rd.alpha > 0
                d_negsig = d_alpha.mul_(rd.oG).mul_(live_mask.to(dt))
                A_, B_ = o.shape
                d_negq = torch.mm(d_negsig.reshape(A_ * B_, P), basis_t).reshape(A_, B_, 6)
                # d alpha / d o = G = oG / o: the constant column sums d(-sigma) = o G d_alpha.
                d_o = d_negq[..., 5] / o.clamp_min(1e-30)
                d_f = torch.bmm(rd.w, g_o[s0:s1])
                d_mu, d_cn = _quad_backward(mu, cn, d_negq)
                flat = sid.reshape(-1)
                gm.index_add_(0, flat, d_mu.reshape(-1, 2))
                gc.index_add_(0, flat, d_cn.reshape(-1, 3))
                go.index_add_(0, flat, d_o.reshape(-1))
                gf.index_add_(0, flat, d_f.reshape(-1, d_f.shape[-1]))
                prefix[s0:s1] += wcg.sum(1)
                tc[s0:s1], live[s0:s1] = rd.advance(tc[s0:s1], live[s0:s1], opts)
            r += 1
        return gm, gc, go, gf, None, None, None


def _quad_backward(
    mu: torch.Tensor, conic: torch.Tensor, d: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Chain rule of ``_quad``: grads of the 6 coefficients -> grads of (mx, my) and (a, b, c)."""
    a, b, c = conic.unbind(-1)
    mx, my = mu.unbind(-1)
    d0, d1, d2, d3, d4, d5 = d.unbind(-1)
    ax_by = a * mx + b * my
    bx_cy = b * mx + c * my
    # q3 = ax_by, q4 = bx_cy, q5 = -(ax_by mx + bx_cy my)/2 = -(a mx^2 + 2 b mx my + c my^2)/2
    d_mx = a * d3 + b * d4 - ax_by * d5
    d_my = b * d3 + c * d4 - bx_cy * d5
    d_a = -0.5 * d0 + mx * d3 - 0.5 * mx * mx * d5
    d_b = -d2 + my * d3 + mx * d4 - mx * my * d5
    d_c = -0.5 * d1 + my * d4 - 0.5 * my * my * d5
    return torch.stack([d_mx, d_my], -1), torch.stack([d_a, d_b, d_c], -1)


def composite(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    feats: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
    tile: int,
    opts: RasterOptions,
    chunk: int = 32,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Composite M culled splats of one view -> (features [H, W, D], alpha [H, W]), differentiable
    w.r.t. means2d [M, 2], conics [M, 3], opacities [M] and feats [M, D]."""
    b = bin_splats(means2d, radii, depths, width, height, tile)
    out, alpha = _Composite.apply(means2d, conics, opacities, feats, b, opts, chunk)
    D = feats.shape[1]
    img = (
        out.reshape(b.nty, b.ntx, tile, tile, D).permute(0, 2, 1, 3, 4).reshape(b.nty * tile, b.ntx * tile, D)
    )
    a = alpha.reshape(b.nty, b.ntx, tile, tile).permute(0, 2, 1, 3).reshape(b.nty * tile, b.ntx * tile)
    return img[:height, :width], a[:height, :width]


# ---------------------------------------------------------------------------------------------
# The same compositing, per pixel in C (cpu_kernels.py); used on CPU whenever the kernels build.


def _ranges(tile_start: torch.Tensor, parts: int) -> list[tuple[int, int]]:
    """Split tiles into ``parts`` contiguous ranges of about equal pair counts."""
    ntiles = tile_start.numel() - 1
    total = int(tile_start[-1])
    if parts <= 1 or total == 0:
        return [(0, ntiles)]
    targets = torch.linspace(0, total, parts + 1, dtype=torch.float64)[1:-1].to(tile_start.dtype)
    cuts = [0, *torch.searchsorted(tile_start, targets).tolist(), ntiles]
    return [(a, b) for a, b in itertools.pairwise(cuts) if b > a]


def _run(fn, jobs: list[tuple]) -> None:
    from . import cpu_kernels

    if len(jobs) == 1:
        fn(*jobs[0])
        return
    futures = [cpu_kernels.pool().submit(fn, *j) for j in jobs]
    for f in futures:
        f.result()


class _CComposite(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, means2d, conics, opac, feats, radii, depths, width, height, tile, opts, lib, stats, valid
    ):
        from . import cpu_kernels
        from .cpu_kernels import ptr

        means2d, conics, opac, feats = (x.detach().contiguous() for x in (means2d, conics, opac, feats))
        dt = means2d.dtype
        M, D = feats.shape
        ntx, nty = -(-width // tile), -(-height // tile)
        ntiles = ntx * nty
        radii = radii.detach().to(dt).contiguous()
        depths = depths.detach().to(dt).contiguous()
        valid_u8 = None if valid is None else valid.to(torch.uint8).contiguous()
        rect = torch.empty(max(M, 1), 4, dtype=torch.int32)
        order = torch.empty(max(M, 1), dtype=torch.int64)
        n_order = ctypes.c_int64(0)
        n_pairs = int(
            lib.bin_prepare(
                M,
                ptr(means2d),
                ptr(radii),
                None if valid_u8 is None else ptr(valid_u8),
                ptr(depths),
                tile,
                ntx,
                nty,
                ptr(rect),
                ptr(order),
                ctypes.byref(n_order),
            )
        )
        tile_start = torch.zeros(ntiles + 1, dtype=torch.int64)
        pair_splat = torch.empty(max(n_pairs, 1), dtype=torch.int64)
        lib.bin_pairs(n_order.value, ptr(order), ptr(rect), ntx, ntiles, ptr(tile_start), ptr(pair_splat))
        out = torch.zeros(height, width, D, dtype=dt)
        alpha = torch.zeros(height, width, dtype=dt)
        t_final = torch.ones(height, width, dtype=dt)
        n_contrib = torch.zeros(height, width, dtype=torch.int32)
        ranges = _ranges(tile_start, 2 * cpu_kernels.get_threads() if cpu_kernels.get_threads() > 1 else 1)
        common = (
            ntx,
            tile,
            width,
            height,
            ptr(means2d),
            ptr(conics),
            ptr(opac),
            ptr(feats),
            D,
            ptr(tile_start),
            ptr(pair_splat),
            opts.alpha_min,
            opts.alpha_max,
            opts.t_min,
            opts.sigma_max,
        )
        n_used = (
            stats.setdefault("n_used", torch.zeros(height, width, dtype=torch.int32))
            if stats is not None
            else None
        )
        _run(
            lib.raster_fwd,
            [
                (
                    a,
                    b,
                    *common,
                    ptr(out),
                    ptr(alpha),
                    ptr(t_final),
                    ptr(n_contrib),
                    None if n_used is None else ptr(n_used),
                )
                for a, b in ranges
            ],
        )
        if stats is not None:
            stats["pairs"] = n_pairs
        ctx.geom = (ntx, tile, width, height, D, opts, lib, ranges)
        ctx.save_for_backward(means2d, conics, opac, feats, tile_start, pair_splat, out, t_final, n_contrib)
        return out, alpha

    @staticmethod
    def backward(ctx, g_out, g_alpha):
        from .cpu_kernels import ptr

        means2d, conics, opac, feats, tile_start, pair_splat, out, t_final, n_contrib = ctx.saved_tensors
        ntx, tile, width, height, D, opts, lib, ranges = ctx.geom
        dt = means2d.dtype
        g_out = torch.zeros_like(out) if g_out is None else g_out.to(dt).contiguous()
        g_alpha = torch.zeros_like(t_final) if g_alpha is None else g_alpha.to(dt).contiguous()
        M = means2d.shape[0]
        # One gradient buffer per tile range: ranges run concurrently and must not share one.
        bufs = [torch.zeros(M, 2 + 3 + 1 + D, dtype=dt) for _ in ranges]
        views = [
            (b[:, 0:2].contiguous(), b[:, 2:5].contiguous(), b[:, 5].contiguous(), b[:, 6:].contiguous())
            for b in bufs
        ]
        common = (
            ntx,
            tile,
            width,
            height,
            ptr(means2d),
            ptr(conics),
            ptr(opac),
            ptr(feats),
            D,
            ptr(tile_start),
            ptr(pair_splat),
            opts.alpha_min,
            opts.alpha_max,
            opts.sigma_max,
            ptr(out),
            ptr(t_final),
            ptr(n_contrib),
            ptr(g_out),
            ptr(g_alpha),
        )
        _run(lib.raster_bwd, [(a, b, *common, *(ptr(x) for x in v)) for (a, b), v in zip(ranges, views)])
        gm, gc, go, gf = (sum(v[i] for v in views) for i in range(4))
        return gm, gc, go, gf, None, None, None, None, None, None, None, None, None


def composite_c(
    means2d: torch.Tensor,
    conics: torch.Tensor,
    opacities: torch.Tensor,
    feats: torch.Tensor,
    radii: torch.Tensor,
    depths: torch.Tensor,
    width: int,
    height: int,
    tile: int,
    opts: RasterOptions,
    stats: dict | None = None,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``composite`` with the C kernels; None where they are unavailable (not CPU, no compiler, D > 8).

    ``stats`` (benchmarks) receives "pairs" and "n_used" [H, W], the contributions per pixel.
    ``valid`` [M] bool skips splats (uncompacted inputs from the C projection).
    """
    from . import cpu_kernels

    if means2d.device.type != "cpu" or tile > 16 or feats.shape[1] > 8:
        return None
    lib = cpu_kernels.load(means2d.dtype)
    if lib is None:
        return None
    return _CComposite.apply(
        means2d, conics, opacities, feats, radii, depths, width, height, tile, opts, lib, stats, valid
    )
