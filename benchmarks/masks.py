"""Mask quality on synthetic surveys: IoU with the ground-truth building labels, and timings.

    python3 benchmarks/masks.py [--seeds 0 1] [--preset quick] [--work /tmp/bim_masks] [--onnx-free]

For each seed: generate (or reuse) the survey, lay out a run folder from its ground truth
(``bim_align.priors.synthetic_inputs``: true cameras as the SfM model, surface samples as the
dense and building clouds, true depth as the dense depth maps), then run the priors stages twice,
once with the no-weights default M0 (projected building cloud) and once with the synthetic-label
stub, and M1/M2/M3 from a 'coarse' alignment (the truth perturbed by 0.5 deg and 0.5 % of the
building diagonal) and from the true alignment. Prints one row per seed and M0 source.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np


def mean_iou(run_root: Path, kind: str, survey) -> float:
    from bim_align.priors.masks import iou, read_mask

    b = survey.label_id("building")
    return float(np.mean([iou(read_mask(run_root / "priors" / "masks" / kind / f"{Path(n).stem}.png"),
                              survey.labels(n) == b) for n in survey.image_names]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bim_masks"))
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from bim_align.priors.config import PriorsConfig
    from bim_align.priors.segmentation import SyntheticLabelSegmenter
    from bim_align.priors.stage import run_m0_and_depth, run_refined_masks
    from bim_align.priors.synthetic_inputs import run_folder_from_survey
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.config import PRESETS, SynthConfig
    from bim_align.synthetic.generate import generate_survey

    rows = []
    for seed in args.seeds:
        sdir = args.work / f"survey_{args.preset}_{seed}"
        if not (sdir / "site.json").is_file():
            generate_survey(sdir, seed=seed, cfg=SynthConfig(**PRESETS[args.preset]["synth"]), preset=args.preset)
        sv = load_survey(sdir)
        for m0_source in ("projected_cloud", "synthetic_labels"):
            rdir = args.work / f"run_{args.preset}_{seed}_{m0_source}"
            shutil.rmtree(rdir, ignore_errors=True)
            inp = run_folder_from_survey(sdir, rdir, seed=seed)
            cfg = PriorsConfig()
            seg = SyntheticLabelSegmenter(sdir) if m0_source == "synthetic_labels" else None
            t0 = time.perf_counter()
            pri = run_m0_and_depth(inp.survey, inp.recon, inp.dense, inp.building, cfg, inp.run, segmenter=seg)
            t_m0 = time.perf_counter() - t0
            row = {"seed": seed, "M0 source": m0_source, "M0": mean_iou(rdir, "M0", sv)}
            for stage in ("coarse", "true"):
                t0 = time.perf_counter()
                run_refined_masks(inp.survey, inp.recon, inp.bim, inp.alignment, pri, cfg, inp.run, stage=stage)
                t_ref = time.perf_counter() - t0
                for k in ("M1", "M2", "M3"):
                    row[f"{k} {stage}"] = mean_iou(rdir, k, sv)
            row["depth ok"] = f"{pri.summary['n_depth_ok']}/{pri.summary['n_views']}"
            row["s/img M0+depth"] = t_m0 / len(sv.image_names)
            row["s/img M1-M3"] = t_ref / len(sv.image_names)
            rows.append(row)
    cols = list(rows[0])
    print(f"\nMask IoU with the ground-truth building labels (mean over images), preset {args.preset}")
    print(" | ".join(f"{c:>16}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]:>16.3f}" if isinstance(r[c], float) else f"{r[c]!s:>16}" for c in cols))
    (args.work / "masks_benchmark.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
