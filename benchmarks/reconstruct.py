"""Benchmark of the reconstruction stages on synthetic surveys: per-step times and accuracy.

    python benchmarks/reconstruct.py --seeds 0 1 2 3 4 --preset quick [--work /tmp/bench_recon]

Generates (or reuses) each survey, runs SfM, dense (torch MVS on CPU, COLMAP PatchMatch with CUDA)
and building extraction, and prints one table row per seed: registered images, reprojection
error, per-step wall times, dense accuracy and coverage, building precision and recall.

    python benchmarks/reconstruct.py --sites /tmp/s5/tune/zoo0 /tmp/s5/tune/zoo7 [--preset quick]

reuses prepared sites instead (each ``SITE/base`` a run folder with ``sfm/`` and ``dense/``, ``SITE/survey``
its survey; a bare run folder with ``--survey`` works too): copies the reconstruction into ``--work``
(the prepared folders stay untouched), runs only building extraction and prints the building cloud's
precision and recall per site (a survey without labels, the real facade, gets precision only).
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
    ap.add_argument("--sites", nargs="+", default=None, help="prepared sites: building extraction only")
    ap.add_argument("--survey", default=None, help="with one --sites run folder: its survey folder")
    args = ap.parse_args(argv)
    if args.sites:
        rows = building_table([Path(x) for x in args.sites], args.preset, Path(args.work), args.survey)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=2))
        return 0

    import torch

    torch.set_num_threads(1)
    from bim_align.config import preset
    from bim_align.io.images import scan_survey
    from bim_align.priors.building_vote import extract_building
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
        bld = extract_building(dense, recon, cfg.building, run, scan)
        bld_s = time.perf_counter() - t
        q = evaluate_reconstruction(run.root, survey)
        row = {
            "seed": seed,
            "registered": f"{recon.registered}/{recon.total}",
            "reproj_px": round(recon.mean_reprojection_error_px, 3),
            "sfm_s": round(sfm_s, 1),
            **{f"sfm_{k}": recon.summary[k] for k in ("extract_s", "match_s", "map_s")},
            "dense_s": round(dense_s, 1),
            "dense_cpu_s": dense.summary.get("cpu_s"),
            **{
                f"dense_{k}": dense.summary.get(k) for k in ("load_s", "sweep_s", "consistency_s", "fusion_s")
            },
            "building_s": round(bld_s, 1),
            "dense_points": dense.n_points,
            "building_points": bld.n_points,
            "ground_removed": bld.ground_plane is not None,
            **{k: (round(v, 5) if isinstance(v, float) else v) for k, v in q.items()},
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = [
        "seed",
        "registered",
        "reproj_px",
        "sfm_s",
        "dense_s",
        "dense_cpu_s",
        "dense_sweep_s",
        "building_s",
        "dense_median_dist_rel_diag",
        "coverage",
        "building_precision",
        "building_recall",
    ]
    print("\n| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r.get(k)) for k in keys) + " |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    return 0


def _prepared_copy(site: Path, work: Path, survey: str | None) -> tuple[Path, Path]:
    """(run folder copy under ``work``, survey folder) of a prepared site; only sfm/ and dense.ply are copied."""
    import shutil

    base = site / "base" if (site / "base" / "sfm").is_dir() else site
    sdir = Path(survey) if survey else site / "survey"
    if not (base / "sfm").is_dir() or not (base / "dense" / "dense.ply").is_file():
        raise SystemExit(f"{site}: no sfm/ and dense/dense.ply (in {base}); prepare the site first")
    dst = work / f"sites_{site.name}"
    if dst.exists():
        shutil.rmtree(dst)
    (dst / "dense").mkdir(parents=True)
    shutil.copytree(base / "sfm", dst / "sfm")
    shutil.copy2(base / "dense" / "dense.ply", dst / "dense" / "dense.ply")
    if (base / "dense" / "depth").is_dir():  # the building stage's photo vote reads the dense depth maps
        (dst / "dense" / "depth").symlink_to((base / "dense" / "depth").resolve())
    return dst, sdir


def building_table(sites: list[Path], preset_name: str, work: Path, survey: str | None = None) -> list[dict]:
    """Building extraction on prepared sites; prints and returns one row per site."""
    from bim_align.artifacts import DenseCloudArtifact, ReconstructionArtifact
    from bim_align.config import preset
    from bim_align.io.images import scan_survey
    from bim_align.priors.building_vote import extract_building
    from bim_align.reconstruct.synthetic_eval import building_precision, evaluate_reconstruction
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic import load_survey

    cfg = preset(preset_name).building
    rows = []
    for site in sites:
        rdir, sdir = _prepared_copy(site, work, survey)
        run = RunFolder(rdir)
        sv = load_survey(sdir)
        scan = scan_survey(sv.images_dir, rdir)
        t = time.perf_counter()
        art = extract_building(
            DenseCloudArtifact(run_dir=str(rdir), method="prepared", n_points=0, depth_dir="dense/depth"),
            ReconstructionArtifact(run_dir=str(rdir), registered=0, total=0, points=0),
            cfg,
            run,
            scan,
        )
        bld_s = time.perf_counter() - t
        labelled = (sdir / "labels").is_dir()
        q = evaluate_reconstruction(rdir, sv) if labelled else building_precision(rdir, sv)
        zoo = sv.site.get("zoo", {})
        si = art.summary
        row = {
            "site": site.name,
            "kind": zoo.get("kind", sv.site.get("kind")),
            "split": zoo.get("split", ""),
            "precision": round(q["building_precision"], 3),
            "recall": round(q["building_recall"], 3) if "building_recall" in q else None,
            "precision_10cm": round(q["building_precision_10cm"], 3)
            if "building_precision_10cm" in q
            else None,
            "points": art.n_points,
            "ground_tilt_deg": si.get("ground_tilt_deg"),
            "ground_rejected": si.get("ground_rejected"),
            "up_source": si.get("camera_up_source"),
            "building_s": round(bld_s, 1),
        }
        rows.append(row)
        print(json.dumps(row), flush=True)
    keys = [
        "site",
        "kind",
        "split",
        "precision",
        "recall",
        "precision_10cm",
        "points",
        "ground_tilt_deg",
        "building_s",
    ]
    print("\n| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(str(r.get(k)) for k in keys) + " |")
    return rows


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    raise SystemExit(main())
