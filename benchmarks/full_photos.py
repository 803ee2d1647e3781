"""The whole pipeline on the 8 full-resolution Herz-Jesu-P8 photos (3072x2048): time, memory, accuracy.

    python benchmarks/full_photos.py [--src ../shared/data/real/herz-jesus-p8] [--preset quick]
                                     [--work /tmp/bim_align_bench_full] [--set SECTION.FIELD=VALUE]
                                     [--rerun-from STAGE] [--json out.json]

The BIM is the real facade case (``synthetic/real_facade.py``: a facade mesh from SIFT tracks
triangulated with the laser-registered cameras, built from the set's 1024 px photos at its default
width), in its own building frame; its correspondences are scaled to the full photos' size
(``scale.scale_correspondences``). ``bim-align run`` then runs on ``full/images`` as a child
process, measured as ``benchmarks/scale.py`` does (the process tree's resident memory sampled
every 0.2 s and charged to the stage that finishes next). Printed: per stage wall time and peak
resident memory (target: at most 3 GB for the whole run), the metrics per stage (px at 3072x2048),
and the SfM camera centres' error after a similarity against ``full/gt_cameras.json`` (target:
at most 2 cm). ``--rerun-from STAGE`` re-measures an existing run folder from that stage on.

Measured (d183a56, 2 shared CPU cores at load average 10-12, quick preset; the real facade is a
validation site, so these numbers are reported, not tuned on): rc 3 (needs_review) in 3892 s, peak
RSS 2.54 GB (before: 4.66 GB, in SfM). Per stage, wall / peak: sfm 165 s / 1.94 GB, dense 78 s /
1.39 GB, initial 68 s / 1.19 GB, coarse 871 s / 2.00 GB, refined masks 74 s / 1.16 GB, fine 2374 s /
2.54 GB, report 83 s / 1.53 GB. SfM centres max 7.8 mm, mean 5.1 mm. Metrics at 3072x2048: init
8.02 px / 4.8 cm, fine 5.38 px / 3.2 cm, manual 2.26 px / 2.4 cm.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

import scale  # the measuring is shared with the scale benchmark

PEAK_TARGET_GB = 3.0
CENTRE_TARGET_M = 0.02


def facade_case(src: Path, work: Path) -> Path:
    """The real facade survey folder (BIM, correspondences, cameras), built once into ``work/facade``."""
    from bim_align.synthetic.real_facade import build_real_facade_case

    out = work / "facade"
    if not (out / "correspondences.json").is_file():
        print(build_real_facade_case(out, src), file=sys.stderr)
    return out


def centre_errors(run_dir: Path, full: Path) -> dict[str, float]:
    """SfM camera centre -> truth distance (m) per photo, after the similarity fitted on the cameras."""
    from bim_align.io.colmap import read_sparse_model
    from bim_align.reconstruct.quality import camera_center_errors
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic.real_facade import load_gt_cameras

    width = next(iter(json.loads((full / "gt_cameras.json").read_text())["images"].values()))["width"]
    model = read_sparse_model(RunFolder(run_dir).sfm_dir)
    return camera_center_errors(model.cameras, load_gt_cameras(full, int(width)))[1]


def report(res: dict[str, Any], errs: dict[str, float]) -> str:
    """The stage table, the accuracy line and the two bars of issue 16."""
    lines = [scale.stage_table([res]), "", "accuracy (mean over images; px at the photos' size)"]
    lines.append(scale.accuracy_table([res]))
    peak_ok = res["peak_rss_gb"] <= PEAK_TARGET_GB
    lines.append(
        f"\npeak RSS {res['peak_rss_gb']:.2f} GB (target <= {PEAK_TARGET_GB:.0f} GB: "
        f"{'met' if peak_ok else 'NOT met'})"
    )
    if errs:
        worst = max(errs.values())
        mean = sum(errs.values()) / len(errs)
        lines.append(
            f"SfM camera centres after a similarity: {len(errs)} photos, max {worst * 1000:.1f} mm, "
            f"mean {mean * 1000:.1f} mm (target <= {CENTRE_TARGET_M * 100:.0f} cm: "
            f"{'met' if worst <= CENTRE_TARGET_M else 'NOT met'})"
        )
    else:
        lines.append("SfM camera centres: no model to compare (SfM failed?)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from bim_align.synthetic.real_facade import DEFAULT_SOURCE

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--src", default=str(DEFAULT_SOURCE), help="the herz-jesus-p8 folder (with full/)")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", default="/tmp/bim_align_bench_full")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    ap.add_argument("--rerun-from", default="", metavar="STAGE", help="re-measure the run from this stage")
    ap.add_argument("--nice", type=int, default=5, help="niceness of the run (shared machines)")
    ap.add_argument("--json", default="", help="also write the results to this JSON file")
    args = ap.parse_args(argv)

    src, work = Path(args.src), Path(args.work)
    full = src / "full"
    work.mkdir(parents=True, exist_ok=True)
    case = facade_case(src, work)
    site = json.loads((case / "site.json").read_text())
    gt = next(iter(json.loads((full / "gt_cameras.json").read_text())["images"].values()))
    corr = scale.scale_correspondences(case, work / "truth_full", int(gt["width"]), int(gt["height"]))
    run_args = ["--images", str(full / "images"), "--bim", str(case / site["bim_file"])]
    run_args += ["--correspondences", str(corr)]
    if args.rerun_from:
        run_args += ["--rerun-from", args.rerun_from]
    sets = [f"bim.units={site['units']}", *args.set]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    label = f"Herz-Jesu full {gt['width']}x{gt['height']}"
    res = scale.measure(label, run_args, work / "run", work, args.preset, sets, args.nice, env)
    try:
        errs = centre_errors(work / "run", full)
    except Exception as e:  # the benchmark reports what it could measure
        print(f"camera centres: {e}", file=sys.stderr)
        errs = {}
    res["centre_errors_m"] = errs
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    print(f"\nquick pipeline on the full-size photos ({label}); command: {' '.join(sys.argv)}")
    print(report(res, errs))
    return 0 if res["rc"] in (0, 3) else 1


if __name__ == "__main__":
    raise SystemExit(main())
