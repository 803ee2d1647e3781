"""COLMAP mapping alone, on finished runs' SfM databases: time and camera accuracy per mapper setting.

    python3 benchmarks/sfm_mapping.py RUN[:CAMERAS_JSON] [RUN ...] \
        [--variant 'ratio1.4={"ba_global_frames_ratio": 1.4, "ba_global_points_ratio": 1.4}'] \
        [--variant 'global={"mapper": "global"}'] [--json out.json]

Each RUN is a finished run folder whose ``work/sfm/database.db`` holds the features and matches
(the SfM stage keeps it). On a copy of it, mapping runs with the project's options
(``reconstruct.sfm.mapping_options`` of the default ``SfmConfig``: the baseline) and then with each
variant (COLMAP option overrides by name, or ``"mapper": "global"`` for GLOMAP), one after the other
in this process, so the ratios compare settings measured side by side. Printed per run and setting:
wall and CPU seconds, the time ratio to the baseline, registered images, 3D points, mean reprojection
error, and, where ground-truth cameras are known (``:CAMERAS_JSON``, or the survey's ``cameras.json``
beside its image folder), the camera centres' RMS error after a similarity in the truth's units. With
runs of different sizes, the growth exponent of each setting's time between the last two
(log(t2/t1) / log(N2/N1); the scale benchmark's bar is 1.3). Nothing in the run folders is written.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from edge_polish import run_survey  # the one reader of a finished run's survey

from bim_align.geometry import umeyama
from bim_align.io.correspondences import load_cameras_json
from bim_align.reconstruct.config import SfmConfig
from bim_align.reconstruct.sfm import mapping_options
from bim_align.run_folder import RunFolder


def parse_run(arg: str) -> tuple[Path, Path | None]:
    """``RUN[:CAMERAS_JSON]`` -> the run folder and the truth cameras (given, or the survey's own)."""
    run_s, _, cams_s = arg.partition(":")
    run = Path(run_s)
    db = RunFolder(run).work_dir / "sfm" / "database.db"
    if not db.is_file():
        raise SystemExit(f"{run}: no SfM database at {db}; run the SfM stage first")
    if cams_s:
        return run, Path(cams_s)
    if (run / "survey.json").is_file():
        image_dir = Path(run_survey(run).image_dir)
        for cand in (image_dir.parent / "cameras.json", image_dir / "cameras.json"):
            if cand.is_file():
                return run, cand
    return run, None


def centre_error(rec: Any, truth_path: Path | None) -> float | None:
    """RMS distance of the registered camera centres to the truth's after a similarity (truth units)."""
    if truth_path is None:
        return None
    truth = {k.rsplit(".", 1)[0]: c for k, c in load_cameras_json(truth_path).items()}
    est = {im.name.rsplit(".", 1)[0]: im for im in rec.images.values() if im.has_pose}
    common = sorted(set(truth) & set(est))
    if len(common) < 3:
        return None
    P = np.array([est[k].projection_center() for k in common])
    Q = np.array([truth[k].center for k in common])
    T = umeyama(P, Q, with_scale=True)
    e = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1)
    return float(np.sqrt(np.mean(e**2)))


def map_once(run: Path, truth: Path | None, name: str, overrides: dict[str, Any]) -> dict[str, Any]:
    """One mapping of the run's database copy with ``overrides``; its time, model and camera error."""
    over = dict(overrides)
    cfg = SfmConfig(mapper=over.pop("mapper", "incremental"))
    fn, opts = mapping_options(cfg, over)
    image_dir = Path(run_survey(run).image_dir)
    with tempfile.TemporaryDirectory(prefix="bim_align_mapping_") as tmp:
        db = Path(tmp) / "database.db"
        shutil.copy(RunFolder(run).work_dir / "sfm" / "database.db", db)
        (Path(tmp) / "models").mkdir()
        c0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        recs = fn(str(db), str(image_dir), str(Path(tmp) / "models"), options=opts)
        wall = time.perf_counter() - t0
        c1 = resource.getrusage(resource.RUSAGE_SELF)
    out: dict[str, Any] = {
        "run": str(run),
        "setting": name,
        "overrides": overrides,
        "wall_s": wall,
        "cpu_s": (c1.ru_utime + c1.ru_stime) - (c0.ru_utime + c0.ru_stime),
        "models": len(recs),
    }
    if recs:
        rec = max(recs.values(), key=lambda r: r.num_reg_images())
        out.update(
            images=rec.num_images(),
            registered=rec.num_reg_images(),
            points=rec.num_points3D(),
            reproj_px=rec.compute_mean_reprojection_error(),
            centre_rms=centre_error(rec, truth),
        )
    return out


def short(run: str) -> str:
    """A run folder's last two path parts (benchmark runs are often all called ``base``)."""
    return "/".join(Path(run).parts[-2:])


def table(rows: list[dict[str, Any]]) -> str:
    """Per run and setting; the ratio to the baseline of the same run; the exponents between the last two runs."""
    lines = [
        "| run | setting | images | wall s | CPU s | / baseline | registered | points | reproj px | centre RMS |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    base = {r["run"]: r["wall_s"] for r in rows if r["setting"] == "baseline"}
    for r in rows:
        ratio = r["wall_s"] / base[r["run"]] if base.get(r["run"]) else float("nan")
        cm = "-" if r.get("centre_rms") is None else f"{r['centre_rms']:.4f}"
        lines.append(
            f"| {short(r['run'])} | {r['setting']} | {r.get('images', '-')} | {r['wall_s']:.1f} | "
            f"{r['cpu_s']:.1f} | {ratio:.2f} | {r.get('registered', 0)} | {r.get('points', 0)} | "
            f"{r.get('reproj_px', float('nan')):.3f} | {cm} |"
        )
    runs = list(dict.fromkeys(r["run"] for r in rows))
    sizes = {r["run"]: r.get("images") for r in rows}
    if len(runs) >= 2 and sizes[runs[-2]] and sizes[runs[-1]] and sizes[runs[-2]] != sizes[runs[-1]]:
        a, b = runs[-2], runs[-1]
        lines.append("")
        lines.append(f"growth exponent of the mapping time, {short(a)} -> {short(b)}:")
        for setting in dict.fromkeys(r["setting"] for r in rows):
            ra = next((r for r in rows if r["run"] == a and r["setting"] == setting), None)
            rb = next((r for r in rows if r["run"] == b and r["setting"] == setting), None)
            if ra and rb:
                n = math.log(sizes[b] / sizes[a])
                lines.append(
                    f"- {setting}: wall {math.log(rb['wall_s'] / ra['wall_s']) / n:.2f}, "
                    f"CPU {math.log(rb['cpu_s'] / ra['cpu_s']) / n:.2f}"
                )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="RUN[:CAMERAS_JSON], smallest survey first")
    ap.add_argument(
        "--variant", action="append", default=[], metavar="NAME=JSON", help="COLMAP option overrides"
    )
    ap.add_argument("--json", default="", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    settings: list[tuple[str, dict[str, Any]]] = [("baseline", {})]
    for v in args.variant:
        name, _, js = v.partition("=")
        settings.append((name, json.loads(js)))
    rows = []
    for arg in args.runs:
        run, truth = parse_run(arg)
        for name, over in settings:
            rows.append(map_once(run, truth, name, over))
            print(f"{run.name} {name}: {rows[-1]['wall_s']:.1f} s", file=sys.stderr)
            if args.json:
                Path(args.json).write_text(json.dumps(rows, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
