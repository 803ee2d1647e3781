"""Benchmark of the reconstruction stages on synthetic surveys: per-step times and accuracy.

    python benchmarks/reconstruct.py --seeds 0 1 2 3 4 --preset quick [--work /tmp/bench_recon]

Generates (or reuses) each survey, runs SfM, dense (torch MVS on CPU, COLMAP PatchMatch with CUDA)
and building extraction, and prints one table row per seed: registered images, reprojection
error, per-step wall times, dense accuracy and coverage, building precision and recall.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", default="/tmp/bim_align_bench_reconstruct")
    ap.add_argument("--regenerate", action="store_true", help="regenerate surveys even if present")
    ap.add_argument("--json", default="", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from bim_align.config import preset
    from bim_align.io.images import scan_survey
    from bim_align.reconstruct.building import extract_building
    from bim_align.reconstruct.dense import run_dense
    from bim_align.reconstruct.sfm import run_sfm
    from bim_align.reconstruct.synthetic_eval import evaluate_reconstruction
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.generate import generate_survey

    cfg = preset(args.preset)
    work = Path(args.work)
    rows = []
    for seed in args.seeds:
        sdir = work / f"survey_{args.preset}_{seed}"
        if args.regenerate or not (sdir / "cameras.json").is_file():
            t = time.perf_counter()
            generate_survey(sdir, seed, cfg.synth, args.preset)
            print(f"seed {seed}: generated survey in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        survey = load_survey(sdir)
        run = RunFolder(work / f"run_{args.preset}_{seed}")
        scan = scan_survey(survey.images_dir, run.root)
        t = time.perf_counter()
        recon = run_sfm(scan, cfg.sfm, run)
        sfm_s = time.perf_counter() - t
        t = time.perf_counter()
        dense = run_dense(scan, recon, cfg.dense, run)
        dense_s = time.perf_counter() - t
        t = time.perf_counter()
        bld = extract_building(dense, recon, cfg.building, run)
        bld_s = time.perf_counter() - t
        q = evaluate_reconstruction(run.root, survey)
        row = {"seed": seed, "registered": f"{recon.registered}/{recon.total}",
               "reproj_px": round(recon.mean_reprojection_error_px, 3), "sfm_s": round(sfm_s, 1),
               **{f"sfm_{k}": recon.summary[k] for k in ("extract_s", "match_s", "map_s")},
               "dense_s": round(dense_s, 1), "dense_cpu_s": dense.summary.get("cpu_s"),
               **{f"dense_{k}": dense.summary.get(k) for k in ("load_s", "sweep_s", "consistency_s", "fusion_s")},
               "building_s": round(bld_s, 1), "dense_points": dense.n_points, "building_points": bld.n_points,
               "ground_removed": bld.ground_plane is not None,
               **{k: (round(v, 5) if isinstance(v, float) else v) for k, v in q.items()}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = ["seed", "registered", "reproj_px", "sfm_s", "dense_s", "dense_cpu_s", "dense_sweep_s", "building_s",
            "dense_median_dist_rel_diag", "coverage", "building_precision", "building_recall"]
    print("\n| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r.get(k)) for k in keys) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
