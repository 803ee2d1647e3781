"""The paper's ablations (Tables 2 and 3) on synthetic surveys with ground-truth cameras.

    python3 benchmarks/ablations.py --seeds 0 1 2 [--preset quick] [--ks 5 10 20] [--runs 1]

Table 2: coarse stage with K in {5, 10, 20} views per step from the same perturbed start
(8 deg, 8 %, 0.4 m; the paper starts from its initial alignment). Table 3: the fine stage from the
best coarse run with BIM-projected masks M1 (the mesh cast at B_coarse) against refined masks M3
(M1 grown by the superpixel instances with more than beta of their pixels inside it, intersected
with the building labels that stand in for M0). 2D RMSE over views in px (mean, median, p95) at
the survey resolution; a run that diverged is N/A, as in the paper.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from refine import per_view_rmse, scene

from bim_align.align.refine import refine_alignment, views_from_synthetic
from bim_align.align.sim3 import perturbation
from bim_align.align.trainer import MeshSilhouette, TrainView
from bim_align.config import resolve_config
from bim_align.errors import DivergenceError
from bim_align.geometry import transform_points


def stats(e: np.ndarray | None) -> str:
    if e is None:
        return "N/A | N/A | N/A"
    return f"{e.mean():.2f} | {np.median(e):.2f} | {np.percentile(e, 95):.2f}"


def masks_m1_m3(
    views: list[TrainView], V: np.ndarray, F: np.ndarray, T: np.ndarray, beta: float
) -> tuple[list[TrainView], list[TrainView]]:
    from bim_align.priors.instances import SuperpixelInstances
    from bim_align.priors.masks import refine_with_labels

    sil = MeshSilhouette(transform_points(T, V), F)
    sp = SuperpixelInstances()
    m1v, m3v = [], []
    for v in views:
        m1 = sil.masks([v.camera], np.eye(4))[0] > 0.5
        m2, _ = refine_with_labels(m1, sp.labels(v.image), beta)
        m3 = m2 & (v.mask > 0.5)  # M0: the survey's building labels (stubbed segmenter)
        m1v.append(TrainView(v.camera, v.image, m1.astype(np.float32), v.inv_depth))
        m3v.append(TrainView(v.camera, v.image, m3.astype(np.float32), v.inv_depth))
    return m1v, m3v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--ks", type=int, nargs="+", default=[5, 10, 20])
    ap.add_argument("--surveys", type=Path, default=Path("/tmp/bim_align_bench_surveys"))
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = resolve_config(args.preset, None)
    t2: dict[int, list[np.ndarray | None]] = {k: [] for k in args.ks}
    t3: dict[str, list[np.ndarray]] = {"M1": [], "M3": []}
    for seed in args.seeds:
        sv, V, F, Tgt, pts, cams, centre = scene(args.surveys, seed, args.preset)
        T0 = perturbation(8.0, 0.08, 0.4, centre, seed + 1) @ Tgt
        views = views_from_synthetic(sv)
        best, best_err = None, np.inf
        for k in args.ks:
            c = cfg.coarse.model_copy(update={"views_per_step": k, "mask": "M0", "max_restarts": 0})
            try:
                T = refine_alignment(V, F, T0, views, c, device=args.device).matrix
            except DivergenceError:
                t2[k].append(None)
                continue
            e = per_view_rmse(T, Tgt, cams, pts)
            t2[k].append(e)
            if e.mean() < best_err:
                best, best_err = T, e.mean()
            print(f"seed {seed} coarse K={k}: {e.mean():.2f} px", flush=True)
        if best is None:
            continue
        m1v, m3v = masks_m1_m3(views, V, F, best, cfg.priors.beta)
        for name, vs in (("M1", m1v), ("M3", m3v)):
            c = cfg.fine.model_copy(update={"mask": "M3"})
            T = refine_alignment(V, F, best, vs, c, device=args.device).matrix
            e = per_view_rmse(T, Tgt, cams, pts)
            t3[name].append(e)
            print(f"seed {seed} fine {name}: {e.mean():.2f} px", flush=True)

    def pooled(es: list[np.ndarray | None]) -> np.ndarray | None:
        if not es or any(e is None for e in es):
            return None
        return np.concatenate(es)

    print(
        f"\nTable 2: coarse stage, K views per step ({args.preset}, seeds {args.seeds}; px over all views)\n"
    )
    print("| K | RMSE mean | RMSE median | RMSE p95 |\n|---|---|---|---|")
    for k in args.ks:
        print(f"| {k} | {stats(pooled(t2[k]))} |")
    print("\nTable 3: fine stage from the best coarse run, mask type\n")
    print("| mask | RMSE mean | RMSE median | RMSE p95 |\n|---|---|---|---|")
    for name in ("M1", "M3"):
        print(f"| {name} | {stats(pooled(t3[name]))} |")


if __name__ == "__main__":
    main()
