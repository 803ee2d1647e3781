"""What each refinement term beyond the paper does: switched to the paper's value, one at a time.

    python3 benchmarks/paper_terms.py --seeds 0 [--preset quick] [--terms silhouette band ...]

On a generator survey with ground-truth cameras, labels and depth (the refine benchmark's setting, so
the masks and depth are exact and only the optimisation differs), the coarse then the fine stage run
from the same perturbed start (8 deg, 8 %, 0.4 m) with the preset as it is ("ours"), then once per
term with that term set to the paper's value in both phases (``bim_align.paper_method.PAPER_TERMS``),
then with every term at the paper's value. Prints the coarse and fine 2D RMSE (px, mean over views)
and the fine result as a ratio to "ours" measured in the same run. The init-stage switches (yaw search,
verification) and the M3 rule are measured by benchmarks/initial.py and benchmarks/masks.py.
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
sys.path.insert(0, str(ROOT / "benchmarks"))

from refine import per_view_rmse, scene

from bim_align.align.refine import refine_alignment, views_from_synthetic
from bim_align.align.sim3 import perturbation
from bim_align.config import resolve_config
from bim_align.errors import DivergenceError
from bim_align.paper_method import PAPER_TERMS

GROUPS: dict[str, tuple[str, ...]] = {
    "silhouette": ("lambda_silhouette",),
    "composite": ("composite",),
    "learn_geometry": ("learn_geometry",),
    "calibrate_depth": ("calibrate_depth",),
    "band": ("silhouette_band",),
    "warmup": ("warmup_steps",),
    "early_stop": ("early_stop_window",),
    "pyramid": ("pyramid_levels",),
    "sh_degree": ("sh_degree",),
}
"""Benchmark rows: a name and the TrainConfig fields set to the paper's value in both phases."""


def paper_value(phase: str, field: str):
    for term in PAPER_TERMS:
        if term.path == f"{phase}.{field}":
            return term.paper
    raise KeyError(f"{phase}.{field} is not a term beyond the paper (bim_align.paper_method.PAPER_TERMS)")


def run_variant(
    sv, V, F, T0, Tgt, pts, cams, views, cfg, fields: tuple[str, ...]
) -> tuple[float, float, float]:
    T = T0
    errs = []
    t0 = time.perf_counter()
    for phase in ("coarse", "fine"):
        upd = {"mask": "M0"}  # the survey's building labels stand in for every mask
        for f in fields:
            try:
                upd[f] = paper_value(phase, f)
            except KeyError:
                continue
        c = getattr(cfg, phase).model_copy(update=upd)
        try:
            T = refine_alignment(V, F, T, views, c).matrix
        except DivergenceError:
            return float("nan"), float("nan"), time.perf_counter() - t0
        errs.append(float(per_view_rmse(T, Tgt, cams, pts).mean()))
    return errs[0], errs[1], time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--surveys", type=Path, default=Path("/tmp/bim_align_bench_surveys"))
    ap.add_argument(
        "--terms",
        nargs="+",
        choices=list(GROUPS),
        default=list(GROUPS),
        help="terms switched one at a time, in this order (every one of them for the all-paper row)",
    )
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = resolve_config(args.preset, None)
    # the all-paper row second: a long run cut short still has it
    variants = [("ours", ()), ("all at the paper's value", tuple(f for t in GROUPS for f in GROUPS[t]))]
    variants += [(t, GROUPS[t]) for t in args.terms]
    rows: dict[str, list[tuple[float, float, float]]] = {name: [] for name, _ in variants}
    for seed in args.seeds:
        sv, V, F, Tgt, pts, cams, centre = scene(args.surveys, seed, args.preset)
        T0 = perturbation(8.0, 0.08, 0.4, centre, seed + 1) @ Tgt
        views = views_from_synthetic(sv)
        for name, fields in variants:
            rows[name].append(run_variant(sv, V, F, T0, Tgt, pts, cams, views, cfg, fields))
            c, f, w = rows[name][-1]
            print(f"seed {seed} {name}: coarse {c:.2f} px, fine {f:.2f} px, {w:.0f} s", flush=True)
    ours = np.array([r[1] for r in rows["ours"]])
    print(
        f"\n| term at the paper's value | coarse px | fine px | fine / ours | wall s |  (seeds {args.seeds}, "
        f"{args.preset} preset, from 8 deg / 8 % / 0.4 m, exact masks and depth)"
    )
    print("|---|---|---|---|---|")
    for name, vals in rows.items():
        a = np.array(vals)
        ratio = np.nanmean(a[:, 1] / ours) if np.isfinite(a[:, 1]).all() else float("nan")
        print(
            f"| {name} | {np.mean(a[:, 0]):.2f} | {np.mean(a[:, 1]):.2f} | {ratio:.2f} | {np.sum(a[:, 2]):.0f} |"
        )


if __name__ == "__main__":
    main()
