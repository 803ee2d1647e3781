"""Scale benchmark: the whole pipeline on synthetic surveys of N photos at 12 MP; wall time and peak memory per stage.

    python benchmarks/scale.py --sizes 24 100 200 [--width 4000 --height 3000] [--preset quick]
                               [--work /tmp/bim_align_bench_scale] [--set coarse.max_views=60] [--json out.json]
    python benchmarks/scale.py --merge a.json b.json   # sizes run apart (or side by side), one table
    python benchmarks/scale.py --sizes 100 200 --work W --rerun-from dense   # re-measure from a stage on
                                                       # an earlier sweep's run folders (idle machine)

Each survey is rendered at ``--render-width`` x ``--render-height`` (default 400x300: rendering 200
photos at 12 MP would take hours) and upscaled (bicubic) to ``--width`` x ``--height`` JPEGs, so the
pipeline decodes, matches and holds photos of the real size. The correspondences, annotated at the
render size, are scaled to the photos' size (``scale_correspondences``), so the metrics are
printed too; the upscaled photos carry no more detail than the render, so a 2D error in photo
pixels is about width / render-width times the native one, and the cm error is comparable with
``--native``'s. ``bim-align run`` runs as a child
process; the process tree's resident memory (the run and every process it starts: COLMAP's SfM
worker, Prefect's server) is sampled every 0.2 s and charged to the stage whose "Finished" line
comes next in the run's log. Printed: per stage the wall time at each N, the ratio to the first N
(the baseline, measured in this same invocation), the growth exponent log(t2/t1)/log(N2/N1) between
the last two sizes (target: at most 1.3), and the peak resident memory (target: at most 6 GB).
``--native`` also runs the first N on the rendered photos themselves: the cost of the pixels alone.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

_FINISHED = re.compile(r"Task run '([\w-]+?)-[0-9a-f]{3}' - Finished in state (\w+)")
_STAGE_DONE = re.compile(r"^\[\s*\d+(?:/\d+)?\] ([\w-]+): (\w+) in ")
"""The console's plain line per finished stage (``console.PlainDisplay``), which replaced Prefect's task lines."""


def tree_rss(proc: Any) -> int:
    """Resident bytes of a psutil process and all its descendants (0 for those that just ended)."""
    import psutil

    total = 0
    try:
        procs = [proc, *proc.children(recursive=True)]
    except psutil.Error:
        return 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total


def run_measured(cmd: list[str], log_path: Path, env: dict[str, str]) -> dict[str, Any]:
    """Run ``cmd``; wall time, peak tree RSS overall and per finished task (in log order), the RSS timeline."""
    import psutil

    t0 = time.perf_counter()
    child = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env
    )
    proc = psutil.Process(child.pid)
    state = {"window": 0, "peak": 0}
    stages: list[dict[str, Any]] = []
    timeline: list[tuple[float, int]] = []
    lock = threading.Lock()

    def sample() -> None:
        while child.poll() is None:
            r = tree_rss(proc)
            with lock:
                state["window"] = max(state["window"], r)
                state["peak"] = max(state["peak"], r)
                timeline.append((time.time(), r))
            time.sleep(0.2)

    th = threading.Thread(target=sample, daemon=True)
    th.start()
    t_last = t0
    with open(log_path, "w") as log:
        assert child.stdout is not None
        for line in child.stdout:
            log.write(line)
            log.flush()  # a long run can be followed while it runs
            m = _FINISHED.search(line) or _STAGE_DONE.match(line)
            if m:
                now = time.perf_counter()
                with lock:
                    stages.append(
                        {
                            "task": m.group(1),
                            "state": m.group(2),
                            "peak_rss": state["window"],
                            "since_last_s": now - t_last,
                        }
                    )
                    state["window"] = 0
                t_last = now
    rc = child.wait()
    th.join(timeout=2)
    return {
        "rc": rc,
        "wall_s": time.perf_counter() - t0,
        "peak_rss": state["peak"],
        "tasks": stages,
        "timeline": timeline,
    }


_LOG_FINISHED = re.compile(
    r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) INFO\s+prefect\.task_runs: Finished in state"
)


def stage_peaks_from_run_log(
    run_log: Path, stage_names: list[str], timeline: list[tuple[float, int]]
) -> dict[str, int] | None:
    """Peak RSS per stage from the run folder's ``log.txt`` (its task-finished times) and the RSS timeline.

    For when the run's console output does not reach the pipe: the k-th finished task is the k-th
    stage record of ``run.json`` (stages run one after another); None when the counts differ.
    """
    from datetime import datetime

    if not run_log.is_file():
        return None
    ends = [
        datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
        for line in run_log.read_text(errors="replace").splitlines()
        if (m := _LOG_FINISHED.match(line))
    ]
    if len(ends) != len(stage_names) or not timeline:
        return None
    out: dict[str, int] = {}
    start = timeline[0][0] - 1.0
    for name, end in zip(stage_names, ends):
        out[name] = max((r for t, r in timeline if start < t <= end + 0.2), default=0)
        start = end
    return out


def upscale_survey(src: Path, dst: Path, width: int, height: int, quality: int = 90) -> int:
    """The survey's photos upscaled to width x height JPEGs in ``dst`` (kept when already there)."""
    import cv2

    dst.mkdir(parents=True, exist_ok=True)
    n = 0
    for p in sorted(src.iterdir()):
        if p.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        out = dst / (p.stem + ".jpg")
        if not out.is_file():
            img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            big = cv2.resize(img, (width, height), interpolation=cv2.INTER_CUBIC)
            tmp = out.with_suffix(".tmp.jpg")
            cv2.imwrite(str(tmp), big, [cv2.IMWRITE_JPEG_QUALITY, quality])
            tmp.replace(out)
        n += 1
    return n


STEP_KEYS = {
    "sfm": ("extract_s", "match_s", "map_s"),
    "dense": ("load_s", "sweep_s", "consistency_s"),
}
"""The timed steps inside a stage's summary, shown under it: incremental mapping is the part of SfM
whose growth with N is least certain (global bundle adjustment)."""


def stage_steps(summary: dict[str, Any]) -> dict[str, float]:
    """The ``*_s`` step times a stage's summary reports (seconds), for the stages that have them."""
    return {k[:-2]: float(v) for k, v in summary.items() if k.endswith("_s") and isinstance(v, (int, float))}


def stage_table(results: list[dict[str, Any]]) -> str:
    """Per stage: wall time and peak RSS at each N, the ratio to the first N, the growth exponent of the last two."""
    names: list[str] = []
    for r in results:
        for k in r["stages"]:
            if k not in names:
                names.append(k)
    base = results[0]
    hdr = f"{'stage':<16}" + "".join(f"{r['label']:>22}" for r in results)
    if len(results) > 1:
        hdr += f"{'ratio last/first':>18}{'exponent':>10}"
    lines = [hdr, "-" * len(hdr)]

    def row(label: str, vals: list[float | None], fmt: str, exponent: bool) -> str:
        s = f"{label:<16}" + "".join(f"{(fmt.format(v) if v is not None else '-'):>22}" for v in vals)
        if len(vals) > 1:
            a, b = vals[0], vals[-1]
            s += f"{(f'{b / a:.2f}' if a and b else '-'):>18}"
            n1, n2 = results[-2]["n"], results[-1]["n"]
            t1, t2 = vals[-2], vals[-1]
            ok = exponent and t1 and t2 and n2 != n1 and t1 > 0.5
            s += f"{(f'{math.log(t2 / t1) / math.log(n2 / n1):.2f}' if ok else '-'):>10}"
        return s

    for k in names:
        w = [r["stages"].get(k, {}).get("wall_s") for r in results]
        m = [r["stages"].get(k, {}).get("peak_rss_gb") for r in results]
        cached = any(r["stages"].get(k, {}).get("cached") for r in results)
        lines.append(row(k + (" (cached)" if cached else ""), w, "{:.1f} s", True))
        lines.append(row("", m, "{:.2f} GB", False))
        for step in STEP_KEYS.get(k, ()):
            vals = [r["stages"].get(k, {}).get("steps", {}).get(step[:-2]) for r in results]
            if any(v is not None for v in vals):
                lines.append(row(f"  {step[:-2]}", vals, "{:.1f} s", True))
    lines.append(row("total", [r["wall_s"] for r in results], "{:.1f} s", True))
    lines.append(row("peak RSS", [r["peak_rss_gb"] for r in results], "{:.2f} GB", False))
    del base
    return "\n".join(lines)


def scale_correspondences(src: Path, dst: Path, width: int, height: int) -> Path:
    """The survey's correspondences (and its ``cameras.json``) rescaled to photos of width x height.

    The annotated pixels are made at the render size; the pipeline sees the photos at their own
    size, so a pixel (x, y) (pixel centres at +0.5) becomes (x * width / w, y * height / h), and the
    cameras the pairs' frame is fitted to are scaled the same way. Returns the new file.
    """
    from bim_align.io.correspondences import load_cameras_json

    cams = load_cameras_json(src / "cameras.json")
    first = next(iter(cams.values()))
    sx, sy = width / first.width, height / first.height
    if abs(sx - sy) > 1e-3 * sx:
        raise ValueError(f"{src}: photos of {first.width}x{first.height} cannot scale to {width}x{height}")
    dst.mkdir(parents=True, exist_ok=True)
    data = json.loads((src / "correspondences.json").read_text())
    for c in data["correspondences"]:
        c["pixel"] = [c["pixel"][0] * sx, c["pixel"][1] * sy]
    scaled = [c.scaled(sx).to_json() for c in cams.values()]
    (dst / "cameras.json").write_text(json.dumps({"cameras": scaled}, indent=1))
    out = dst / "correspondences.json"
    out.write_text(json.dumps(data, indent=1))
    return out


def run_accuracy(out: Path) -> dict[str, dict[str, float | None]]:
    """Per stage of the run's ``metrics.json``: mean 2D RMSE (px) over images, mean 3D RMSE (cm), ray misses."""
    p = out / "metrics.json"
    if not p.is_file():
        return {}
    acc: dict[str, dict[str, float | None]] = {}
    for k, st in json.loads(p.read_text()).get("stages", {}).items():
        acc[k] = {
            "px": (st.get("rmse_px") or {}).get("mean"),
            "cm": (st.get("rmse_cm") or {}).get("mean"),
            "ray_misses": st.get("n_ray_misses"),
        }
    return acc


def accuracy_table(results: list[dict[str, Any]]) -> str:
    """Per run and stage: mean 2D RMSE (px at the photos' size) and 3D RMSE (cm) against the correspondences."""
    lines = []
    for r in results:
        acc = r.get("accuracy") or {}
        cells = [
            f"{k} {a['px']:.2f} px / " + (f"{a['cm']:.1f} cm" if a["cm"] is not None else "- cm")
            for k, a in acc.items()
            if a["px"] is not None
        ]
        lines.append(f"{r['label']}: " + ("; ".join(cells) if cells else "no metrics"))
    return "\n".join(lines)


def measure(
    label: str,
    run_args: list[str],
    out: Path,
    work: Path,
    preset: str,
    sets: list[str],
    nice: int,
    env: dict[str, str],
) -> dict[str, Any]:
    """One ``bim-align run`` (``run_args``: its inputs), measured: wall time, peak RSS overall and per stage."""
    cmd = ["nice", "-n", str(nice), sys.executable, "-m", "bim_align.cli", "run", *run_args]
    cmd += ["--out", str(out), "--preset", preset]
    for s in sets:
        cmd += ["--set", s]
    print(f"{label}: {' '.join(cmd)}", file=sys.stderr)
    m = run_measured(cmd, work / f"{out.name}.log", env)
    run_json = out / "run.json"
    rec = json.loads(run_json.read_text()) if run_json.is_file() else {}
    peaks: dict[str, int] = {}
    for t in m["tasks"]:  # a mapped task finishes many times: its peak is the largest
        peaks[t["task"]] = max(peaks.get(t["task"], 0), t["peak_rss"])
    recs = rec.get("stages") or {}
    by_log = None if peaks else stage_peaks_from_run_log(out / "log.txt", list(recs), m["timeline"])
    stages: dict[str, dict[str, Any]] = {}
    for k, st in recs.items():
        task = next((t for t in peaks if t == k), None) or next((t for t in peaks if k in t), None)
        peak = peaks[task] if task else (by_log or {}).get(k)
        cached = st.get("status") == "cached"
        stages[k] = {
            # a stage served from the cache (--rerun-from) keeps the time it was computed in, and no peak
            "wall_s": st.get("compute_wall_s") if cached else st.get("wall_s"),
            "status": st.get("status"),
            "cached": cached,
            "peak_rss_gb": peak / 1e9 if peak is not None and not cached else None,
            "steps": stage_steps(st.get("summary") or {}),
        }
    res = {
        "label": label,
        "rc": m["rc"],
        "status": rec.get("status"),
        "wall_s": m["wall_s"],
        "peak_rss_gb": m["peak_rss"] / 1e9,
        "stages": stages,
        "tasks": m["tasks"],
        "timeline": m["timeline"][::25],
        "accuracy": run_accuracy(out),
    }
    print(
        f"{label}: rc {m['rc']} status {res['status']} {m['wall_s']:.0f} s, peak RSS {res['peak_rss_gb']:.2f} GB",
        file=sys.stderr,
    )
    return res


def recomputed_before(stages: dict[str, dict[str, Any]], rerun_from: str) -> list[str]:
    """The stages before ``rerun_from`` (in run.json's order) that were computed, not served from the cache."""
    names = list(stages)
    if rerun_from not in names:
        return []
    before = names[: names.index(rerun_from)]
    return [
        k for k in before if k != "survey" and stages[k].get("status") != "cached"
    ]  # the scan always runs


def measure_survey(
    label: str, n: int, sdir: Path, images: Path, work: Path, args: argparse.Namespace, env: dict[str, str]
) -> dict[str, Any]:
    """One synthetic survey's run; its correspondences scaled to the photos' size when they were upscaled."""
    bim = next(p for p in (sdir / "bim.obj", *sorted(sdir.glob("bim*.obj"))) if p.is_file())
    out = work / f"run_{label.replace(' ', '_').replace('=', '')}"
    run_args = ["--images", str(images), "--bim", str(bim)]
    if (sdir / "correspondences.json").is_file():
        corr = sdir / "correspondences.json"
        if images.name != "images":  # upscaled photos: the render-size pixels would be meaningless
            corr = scale_correspondences(
                sdir, images.parent / f"{images.name}_truth", args.width, args.height
            )
        run_args += ["--correspondences", str(corr)]
    if args.rerun_from:
        run_args += ["--rerun-from", args.rerun_from]
    res = measure(label, run_args, out, work, args.preset, args.set, args.nice, env)
    res["n"] = n
    if args.rerun_from:
        res["recomputed_before_rerun"] = recomputed_before(res["stages"], args.rerun_from)
        if res["recomputed_before_rerun"]:
            print(
                f"{label}: {', '.join(res['recomputed_before_rerun'])} ran again instead of coming from the cache "
                "(the config or code changed since the earlier sweep): their times are this run's",
                file=sys.stderr,
            )
    res["images"] = str(images)
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[24, 100, 200])
    ap.add_argument("--width", type=int, default=4000)
    ap.add_argument("--height", type=int, default=3000)
    ap.add_argument("--render-width", type=int, default=400)
    ap.add_argument("--render-height", type=int, default=300)
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", default="/tmp/bim_align_bench_scale")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="passed on to bim-align run (repeatable)",
    )
    ap.add_argument(
        "--native", action="store_true", help="also run the first N on the rendered photos themselves"
    )
    ap.add_argument(
        "--rerun-from",
        default="",
        metavar="STAGE",
        help="reuse the run folders of an earlier sweep and compute STAGE and the later stages again "
        "(bim-align run --rerun-from): re-measures them on an idle machine; earlier stages show the "
        "times they were computed in, marked (cached)",
    )
    ap.add_argument("--nice", type=int, default=10, help="niceness of the runs (shared machines)")
    ap.add_argument("--json", default="", help="also write the results to this JSON file")
    ap.add_argument(
        "--merge",
        nargs="+",
        default=[],
        metavar="JSON",
        help="print the tables of earlier --json results together (sizes run apart), running nothing",
    )
    args = ap.parse_args(argv)
    if args.merge:
        merged = sorted(
            (r for f in args.merge for r in json.loads(Path(f).read_text())), key=lambda r: r["n"]
        )
        print(f"merged from {', '.join(args.merge)}; baseline = {merged[0]['label']}")
        print(stage_table(merged))
        print("\naccuracy (mean over images; px at the photos' size)")
        print(accuracy_table(merged))
        return 0

    from bim_align.synthetic.config import SynthConfig
    from bim_align.synthetic.generate import generate_survey

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    results: list[dict[str, Any]] = []
    for n in args.sizes:  # each size generated just before its run: a stopped sweep keeps its finished sizes
        sdir = work / f"survey_{n}_{args.render_width}x{args.render_height}_s{args.seed}"
        if not (sdir / "cameras.json").is_file():
            t = time.perf_counter()
            generate_survey(
                sdir,
                args.seed,
                SynthConfig(n_images=n, width=args.render_width, height=args.render_height),
                args.preset,
            )
            print(
                f"N={n}: rendered at {args.render_width}x{args.render_height} in {time.perf_counter() - t:.0f} s",
                file=sys.stderr,
            )
        big = sdir / f"images_{args.width}x{args.height}"
        t = time.perf_counter()
        upscale_survey(sdir / "images", big, args.width, args.height)
        print(
            f"N={n}: photos at {args.width}x{args.height} ({time.perf_counter() - t:.0f} s)", file=sys.stderr
        )
        runs = [(f"N={n} native", sdir / "images")] if args.native and not results else []
        runs.append((f"N={n} {args.width}x{args.height}", big))
        for label, images in runs:
            results.append(measure_survey(label, n, sdir, images, work, args, env))
            if args.json:  # after every run: a long sweep that is stopped keeps what it measured
                Path(args.json).write_text(json.dumps(results, indent=1))

    print(
        f"\nquick pipeline at {args.width}x{args.height} (rendered at {args.render_width}x{args.render_height}, "
        f"upscaled); baseline = {results[0]['label']}"
    )
    print(stage_table(results))
    print("\naccuracy (mean over images; px at the photos' size)")
    print(accuracy_table(results))
    bad = [r["label"] for r in results if r["rc"] not in (0, 3)]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
