"""Coarse + fine alignment on synthetic surveys with ground-truth cameras: accuracy and speed.

    python3 benchmarks/refine.py --seeds 0 1 2 3 4 --preset quick [--surveys DIR] [--device cpu|cuda]

Per seed: 2D RMSE (mean over views, px at the survey's resolution, against the true BIM->world
transform) of the start (a random 8 deg / 8 % / 0.4 m perturbation of the truth, or --start init
for the paper-style initial alignment), coarse and fine; the manual baseline (Umeyama on the
survey's 30 picked pairs, 2 cm noise); scale errors; time per step and wall time of both stages.
Prints a markdown table. The whole pipeline (SfM cameras, initial alignment) is the survey flow's
business; this isolates the refinement. On a CUDA machine ``--device cuda`` uses gsplat.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bim_align.align.gaussians import sample_surface
from bim_align.align.refine import load_mesh, refine_alignment, views_from_synthetic
from bim_align.align.sim3 import perturbation
from bim_align.config import resolve_config


def scene(surveys: Path, seed: int, preset: str) -> tuple:
    """A survey with its BIM mesh, true BIM -> world, 3000 BIM check points, cameras and the building centre."""
    sv = survey(surveys, seed, preset)
    V, F = load_mesh(sv.bim_path)
    Tgt = sv.bim_to_world
    pts = sample_surface(V, F, 3000, seed=7).points
    cams = [sv.cameras[n] for n in sorted(sv.cameras)]
    return sv, V, F, Tgt, pts, cams, (pts @ Tgt[:3, :3].T + Tgt[:3, 3]).mean(0)


def per_view_rmse(T: np.ndarray, ref: np.ndarray, cams: list, pts: np.ndarray) -> np.ndarray:
    out = []
    for cam in cams:
        a, _ = cam.project(pts @ ref[:3, :3].T + ref[:3, 3])
        b, _ = cam.project(pts @ T[:3, :3].T + T[:3, 3])
        out.append(np.sqrt(np.mean(np.sum((a - b) ** 2, 1))))
    return np.asarray(out)


def manual_baseline(sv) -> np.ndarray:
    from bim_align.align.sim3 import umeyama

    pairs = sv.correspondences()["pairs"]
    src = np.array([p["bim"] for p in pairs], float)
    dst = np.array([p["asbuilt"] for p in pairs], float)
    return umeyama(src, dst)


def survey(root: Path, seed: int, preset: str):
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.generate import generate_survey

    out = root / f"{preset}_seed{seed}"
    if not (out / "site.json").is_file():
        generate_survey(out, seed=seed, cfg=resolve_config(preset, None).synth, preset=preset)
    return load_survey(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--surveys", type=Path, default=Path("/tmp/bim_align_bench_surveys"))
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--deg", type=float, default=8.0)
    ap.add_argument("--ds", type=float, default=0.08)
    ap.add_argument("--dt", type=float, default=0.4, help="start translation error in metres")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = resolve_config(args.preset, None)
    rows = []
    for seed in args.seeds:
        sv, V, F, Tgt, pts, cams, centre = scene(args.surveys, seed, args.preset)
        T = perturbation(args.deg, args.ds, args.dt, centre, seed + 1) @ Tgt
        views = views_from_synthetic(sv)
        err = {"start": per_view_rmse(T, Tgt, cams, pts)}
        scale = {}
        timing = {}
        t0 = time.perf_counter()
        for stage in ("coarse", "fine"):
            c = getattr(cfg, stage).model_copy(update={"mask": "M0"})  # GT building labels stand in for M0/M3
            out = refine_alignment(V, F, T, views, c, device=args.device)
            T = out.matrix
            err[stage] = per_view_rmse(T, Tgt, cams, pts)
            scale[stage] = float(np.cbrt(np.linalg.det(T[:3, :3]) / np.linalg.det(Tgt[:3, :3]))) - 1
            timing[stage] = (out.result.steps, out.result.time_per_step_s)
        wall = time.perf_counter() - t0
        err["manual"] = per_view_rmse(manual_baseline(sv), Tgt, cams, pts)
        rows.append((seed, err, scale, timing, wall))
        print(
            f"seed {seed}: "
            + ", ".join(f"{k} {v.mean():.2f}" for k, v in err.items())
            + f" px; {wall:.0f} s",
            flush=True,
        )
    w, h = cams[0].width, cams[0].height
    print(
        f"\n| seed | start px | coarse px | fine px | manual px | coarse scale % | fine scale % | "
        f"coarse steps x s | fine steps x s | wall s |  ({w}x{h}, mean over views of per-view RMSE)"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for seed, err, scale, timing, wall in rows:
        print(
            f"| {seed} | {err['start'].mean():.2f} | {err['coarse'].mean():.2f} | {err['fine'].mean():.2f} | "
            f"{err['manual'].mean():.2f} | {100 * scale['coarse']:+.2f} | {100 * scale['fine']:+.3f} | "
            f"{timing['coarse'][0]} x {timing['coarse'][1]:.2f} | {timing['fine'][0]} x {timing['fine'][1]:.2f} | "
            f"{wall:.0f} |"
        )
    fine = np.array([r[1]["fine"].mean() for r in rows])
    print(
        f"\nfine <= 1.0 px on {int((fine <= 1.0).sum())} of {len(rows)} seeds; median fine {np.median(fine):.2f} px"
    )


if __name__ == "__main__":
    main()
