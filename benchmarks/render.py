"""Benchmark of the CPU rasterizer: forward and forward+backward, one view, a building of Gaussians.

    python3 benchmarks/render.py                       # the full grid (takes a few minutes)
    python3 benchmarks/render.py --sizes 50000 --res 160x120,320x240 --reps 5

For every (N Gaussians, resolution) it prints median wall and CPU time of the forward pass and of
forward+backward (gradients for means, quats, scales, opacities, colours), the peak resident memory
the case added, the work done ((tile, splat) pairs, contributions = (pixel, splat) pairs that
actually blend), and an arithmetic lower bound: contributions and projections times an idealised
flop count, divided by the peak FMA rate measured here with a large matmul (so "xLB" says how far
from a perfect per-pixel rasterizer we are, in wall time and in CPU time per core; memory traffic
and culling tests are ignored). On the
small cases the naive dense implementation (every splat against every pixel, autograd) runs in the
same run, and its time is printed as a ratio to ours. Every row runs in a fresh process, so the
peak memory (resident-set high-water mark above the process's size before the case) is its own. Wall time on a shared machine is noisy
(load average printed); CPU time is the work actually done, summed over threads.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bim_align.render import DEFAULT_OPTIONS, cpu_kernels, render_dense, render_torch
from bim_align.render.demo_scene import building_gaussians, drone_camera
from bim_align.render.projection import project_c, view_colors
from bim_align.render.rasterize import auto_tile_size, composite_c

# Idealised flops: per contribution (quadratic form 8, exp ~10, alpha/transmittance 4, 4-channel
# blend 8) and per projected Gaussian (quaternion, 3x3 products, 2x2 inverse, box).
FLOPS_PIX_FWD, FLOPS_PIX_BWD = 30, 70
FLOPS_PROJ_FWD, FLOPS_PROJ_BWD = 250, 600


def _rss_kib(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return 0


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_flops(threads: int) -> float:
    """FMA throughput (flop/s) of this machine: a float32 matmul, scaled to ``threads`` cores."""
    a = torch.randn(1024, 1024)
    b = torch.randn(1024, 1024)
    torch.mm(a, b)
    best = 1e9
    for _ in range(5):
        t = time.thread_time()
        torch.mm(a, b)
        best = min(best, time.thread_time() - t)
    return 2 * 1024**3 / best * threads


def _timed(fn, reps: int, warm: bool = True) -> tuple[float, float]:
    """Median wall and CPU (process, all threads) seconds of ``fn`` (after one warm-up call)."""
    if warm:
        fn()
    walls, cpus = [], []
    for _ in range(reps):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def _work(scene, vm, K, w, h) -> tuple[int, int]:
    """(tile, splat) pairs and contributions of one render."""
    lib = cpu_kernels.load(torch.float32)
    with torch.no_grad():
        m2, cn, z, radii, valid = project_c(*scene[:4], vm, K, w, h, 0.01, 1e10, DEFAULT_OPTIONS, lib)
        feats = torch.cat([view_colors(scene[0], scene[4], vm[None], None)[0], z[:, None]], -1)
        stats: dict = {}
        composite_c(
            m2, cn, scene[3], feats, radii, z, w, h, auto_tile_size(w, h, "c"), DEFAULT_OPTIONS, stats, valid
        )
    return int(stats["pairs"]), int(stats["n_used"].sum())


def bench_case(fn, scene, vm, K, w, h, reps: int, warm: bool = True) -> dict:
    vms, Ks = vm[None], K[None]

    def fwd():
        with torch.no_grad():
            fn(*scene, vms, Ks, w, h)

    leaves = [x.clone().requires_grad_() for x in scene]
    g = torch.Generator().manual_seed(0)
    weights = [
        torch.rand(1, h, w, 3, generator=g),
        torch.rand(1, h, w, generator=g),
        torch.rand(1, h, w, generator=g),
    ]

    def fwd_bwd():
        for x in leaves:
            x.grad = None
        outs = fn(*leaves, vms, Ks, w, h)
        sum((o * wt).sum() for o, wt in zip(outs, weights)).backward()

    import gc

    gc.collect()
    base = _rss_kib("VmRSS")
    ok = _reset_peak()
    f_wall, f_cpu = _timed(fwd, reps, warm)
    b_wall, b_cpu = _timed(fwd_bwd, reps, warm)
    peak = (_rss_kib("VmHWM") - base) / 1024 if ok else float("nan")
    return {"f_wall": f_wall, "f_cpu": f_cpu, "b_wall": b_wall, "b_cpu": b_cpu, "peak_mb": peak}


def run_case(n: int, w: int, h: int, impl: str, reps: int, threads: int) -> dict:
    """One case in this (fresh) process: timings, peak memory above the scene's own, work counts."""
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    cpu_kernels.set_threads(threads)
    scene = building_gaussians(n)
    vm, K = drone_camera(w, h)
    pairs, contrib = _work(scene, vm, K, w, h)
    fn = {"c": render_torch, "tiles": lambda *a: render_torch(*a, impl="tiles"), "dense": render_dense}[impl]
    # The dense reference takes seconds per call: one timed call, no warm-up.
    r = bench_case(fn, scene, vm, K, w, h, 1 if impl == "dense" else reps, warm=impl != "dense")
    r.update(pairs=pairs, contrib=contrib)
    return r


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="10000,50000,200000")
    ap.add_argument("--res", default="160x120,320x240,640x480")
    ap.add_argument("--threads", type=int, default=2, help="C worker threads (torch ops run on 1 thread)")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument(
        "--dense", default="10000@160x120", help="cases also run with the dense reference, N@WxH,..."
    )
    ap.add_argument(
        "--tiles", default="50000@160x120", help="cases also run with the pure-torch tile compositor"
    )
    ap.add_argument("--case", default=None, help=argparse.SUPPRESS)  # N@WxH:impl, run in a child process
    args = ap.parse_args()
    if args.case:
        key, impl = args.case.split(":")
        n, wh = key.split("@")
        w, h = (int(v) for v in wh.split("x"))
        print(json.dumps(run_case(int(n), w, h, impl, args.reps, args.threads)))
        return
    torch.set_num_threads(1)
    if cpu_kernels.load(torch.float32) is None:
        sys.exit("the C kernels did not build (no C compiler?): nothing to benchmark but the torch fallback")
    sizes = [int(s) for s in args.sizes.split(",")]
    res = [tuple(int(v) for v in r.split("x")) for r in args.res.split(",")]
    dense = {c for c in args.dense.split(",") if c}
    tiles = {c for c in args.tiles.split(",") if c}
    flops = peak_flops(args.threads)
    print(
        f"# {dt.datetime.now(dt.UTC):%Y-%m-%d %H:%M} UTC, {os.cpu_count()} CPUs, load avg "
        f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}, C workers {args.threads}, torch threads 1, "
        f"peak {flops / 1e9:.0f} GFLOP/s (sgemm x threads), torch {torch.__version__}; one process per row"
    )
    print(
        f"{'N':>7} {'res':>8} {'impl':>6} | {'fwd ms':>7} {'cpu':>6} | {'f+b ms':>7} {'cpu':>6} | {'peak MB':>7} | "
        f"{'pairs':>8} {'contrib':>9} | {'LB f+b':>6} {'xLB':>4} {'cpu':>4} | vs dense f / f+b"
    )
    for n in sizes:
        for w, h in res:
            key = f"{n}@{w}x{h}"
            impls = ["c"] + (["tiles"] if key in tiles else []) + (["dense"] if key in dense else [])
            ours = None
            for impl in impls:
                out = subprocess.run(
                    [
                        sys.executable,
                        __file__,
                        "--case",
                        f"{key}:{impl}",
                        "--reps",
                        str(args.reps),
                        "--threads",
                        str(args.threads),
                    ],
                    capture_output=True,
                    text=True,
                    check=True,
                )
                r = json.loads(out.stdout.strip().splitlines()[-1])
                ours = ours or r
                lb_f = (r["contrib"] * FLOPS_PIX_FWD + n * FLOPS_PROJ_FWD) / flops
                lb_b = lb_f + (r["contrib"] * FLOPS_PIX_BWD + n * FLOPS_PROJ_BWD) / flops
                ratio = ""
                if impl != "c":
                    ratio = f"x{r['f_wall'] / ours['f_wall']:.0f} / x{r['b_wall'] / ours['b_wall']:.0f} (ours faster)"
                print(
                    f"{n:>7} {w:>4}x{h:<4}{impl:>6} | {r['f_wall'] * 1e3:7.1f} {r['f_cpu'] * 1e3:6.1f} | "
                    f"{r['b_wall'] * 1e3:7.1f} {r['b_cpu'] * 1e3:6.1f} | {r['peak_mb']:7.0f} | {r['pairs']:8d} "
                    f"{r['contrib']:9d} | {lb_b * 1e3:6.2f} {r['b_wall'] / lb_b:4.0f} "
                    f"{r['b_cpu'] / (lb_b * args.threads):4.0f} | {ratio}",
                    flush=True,
                )


if __name__ == "__main__":
    main()
