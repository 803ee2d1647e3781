"""Per-element progress status against the truth of site-zoo surveys (issue 17).

    python3 benchmarks/progress.py --split tuning|validation [--zoo-seeds 3 15] [--work DIR] [--reuse]
                                   [--preset quick] [--declare-bim] [--json FILE]
                                   [--displace N] [--alignment run|truth] [--runs DIR]

Per site: generate the zoo survey (``--displace N``: N built elements moved 1-5 cm off the BIM), run
the pipeline (``bim-align run``: the whole of it for ``--alignment run``, up to ``load-bim`` for
``--alignment truth``), assess every element under the chosen alignment (the run's final one, or
the generator's BIM -> world similarity mapped into the SfM frame: accuracy.py's oracle), then
print the confusion matrix against the truth in the survey's ``site.json``: elements in
``bim_not_on_site`` are not built, those in ``bim_displaced`` deviate, the rest are built. The
assessment uses the BIM's true unit from site.json, so tolerances and offsets are in cm.
``--runs DIR`` reads finished runs instead (``DIR/zoo<seed>/{survey,trial0|run}``, read only: the
assessment writes nothing there). Below the matrices: accuracy over the visible elements, precision and recall of
``not_built`` and, for displaced elements, the offsets recovered within 1 cm or 30 % (the issue's
targets: >= 95 %, >= 0.9, >= 0.9). ``--split validation`` is the frozen zoo 1000-1011: report it,
never tune on it. ``--reuse`` keeps surveys and finished runs of an earlier call in ``--work``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
for _p in (ROOT, ROOT / "benchmarks"):  # bim_align from this tree; accuracy.py's oracle beside us
    if str(_p) not in sys.path:
        sys.path.insert(0, str(_p))

from bim_align.progress.score import (
    StatusScore,
    confusion_markdown,
    offset_norm_cm,
    pooled,
    score_statuses,
)


def _displacement_cm(v: Any) -> float:
    """A ``bim_displaced`` entry's magnitude in cm: the zoo's record, or a bare vector in metres."""
    return float(v["magnitude_cm"]) if isinstance(v, dict) else offset_norm_cm(v)


def site_truth(site_json: dict[str, Any]) -> tuple[dict[str, str], dict[str, float]]:
    """(id -> built | deviating | not_built, id -> true displacement in cm) from a zoo ``site.json``."""
    roles = site_json.get("bim_element_roles") or {}
    if not roles:
        raise SystemExit("site.json has no bim_element_roles: not a site-zoo survey (regenerate it)")
    absent = set(site_json.get("bim_not_on_site") or [])
    displaced = {str(k): _displacement_cm(v) for k, v in (site_json.get("bim_displaced") or {}).items()}
    truth = {
        str(i): ("not_built" if i in absent else "deviating" if i in displaced else "built") for i in roles
    }
    return truth, displaced


def _bim_args(survey_dir: Path, site_json: dict[str, Any], declare: bool) -> list[str]:
    args = ["--bim", str(survey_dir / site_json["bim_file"])]
    if declare:
        units = site_json.get("units")
        up = (site_json.get("up_axis") or "").lower()
        args += (["--set", f"bim.units={units}"] if units else []) + (
            ["--set", f"bim.up_axis={up}"] if up else []
        )
    return args


def oracle_bim_to_sfm(survey_dir: Path, sfm_dir: Path, seed: int) -> np.ndarray:
    """The true BIM -> SfM similarity: accuracy.py's oracle (truth BIM -> world, world -> SfM by the cameras)."""
    from accuracy import baseline_transforms

    from bim_align.synthetic.survey import load_survey

    return baseline_transforms(load_survey(survey_dir), sfm_dir, seed)["oracle"]


def true_bim_artifact(run_dir: Path, survey_dir: Path, site: dict[str, Any]) -> Any:
    """The run's loaded BIM (``run/bim/``) described with its true unit from site.json (alpha known)."""
    from bim_align.artifacts import BimArtifact
    from bim_align.io.bim import add_bim_files, metres_per_unit

    m = metres_per_unit(site.get("units"))
    art = BimArtifact(
        run_dir=str(run_dir),
        sources=[str(survey_dir / site["bim_file"])],
        units=site.get("units") or "unknown",
        alpha_cm_per_bim_unit=None if m is None else 100.0 * m,
    )
    return add_bim_files(art, run_dir / "bim")


def _pipeline(sdir: Path, rdir: Path, site: dict[str, Any], args: argparse.Namespace, log) -> str | None:
    """Run ``bim-align run`` into ``rdir`` (whole, or up to load-bim for the truth alignment); error text or None."""
    if rdir.exists():
        shutil.rmtree(rdir)
    cli = shutil.which("bim-align")
    cmd = ([cli] if cli and not args.in_tree else [sys.executable, "-m", "bim_align.cli"]) + [
        "run",
        "--images",
        str(sdir / "images"),
        *_bim_args(sdir, site, args.declare_bim),
        "--out",
        str(rdir),
        "--preset",
        args.preset,
        "--device",
        "cpu",
    ]
    if args.alignment == "truth":
        cmd += ["--end-with", "load-bim"]
    log(f"{sdir.parent.name}: {' '.join(cmd)}")
    res = subprocess.run(cmd, check=False, capture_output=True, text=True)
    if res.returncode not in (0, 3) or not (rdir / "bim" / "mesh.npz").is_file():
        return f"exit {res.returncode}: " + (res.stderr or res.stdout)[-600:]
    return None


def _site_dirs(seed: int, args: argparse.Namespace, log) -> tuple[Path, Path, str | None]:
    """(survey folder, run folder, error) of one site: read from --runs, or made in --work."""
    from bim_align.synthetic.zoo import generate_zoo_survey

    if args.runs:
        base = args.runs / f"zoo{seed}"
        rdir = next((base / n for n in ("trial0", "run") if (base / n / "sfm").is_dir()), base / "run")
        return base / "survey", rdir, None
    work = args.work / (f"zoo{seed}" + (f"d{args.displace}" if args.displace else ""))
    sdir, rdir = work / "survey", work / "run"  # a whole run serves the truth alignment too
    if not (args.reuse and (sdir / "site.json").is_file()):
        log(f"zoo {seed}: making the survey")
        generate_zoo_survey(sdir, seed, preset=args.preset, displace=args.displace)
    done = rdir / ("alignment.json" if args.alignment == "run" else "bim/mesh.npz")
    err = None
    if not (args.reuse and done.is_file()):
        err = _pipeline(sdir, rdir, json.loads((sdir / "site.json").read_text()), args, log)
    return sdir, rdir, err


def run_site(seed: int, args: argparse.Namespace, log) -> dict[str, Any]:
    from bim_align.align.alignment_file import read_alignment
    from bim_align.progress.config import ProgressConfig
    from bim_align.progress.stage import assess_run, load_evidence
    from bim_align.run_folder import RunFolder, needs_review
    from bim_align.synthetic.zoo import zoo_site

    t0 = time.perf_counter()
    sdir, rdir, err = _site_dirs(seed, args, log)
    kind = zoo_site(seed).kind
    if err:
        return {"seed": seed, "kind": kind, "error": err, "wall_s": time.perf_counter() - t0}
    site = json.loads((sdir / "site.json").read_text())
    cfg = ProgressConfig.model_validate(args.progress_overrides)
    oracle = oracle_bim_to_sfm(sdir, rdir / "sfm", seed)
    doc = read_alignment(rdir) if args.alignment == "run" else None
    if args.alignment == "run" and doc is None:
        return {"seed": seed, "kind": kind, "error": f"{rdir} has no alignment.json", "wall_s": 0.0}
    T = oracle if doc is None else np.asarray(doc["bim_to_sfm"], dtype=np.float64)
    bim = true_bim_artifact(rdir, sdir, site)
    ev = load_evidence(RunFolder(rdir), bim, cfg)
    res = assess_run(ev, T, bim.alpha_cm_per_bim_unit, cfg)
    truth, offsets = site_truth(site)
    score = score_statuses(res.elements, truth, offsets)
    run_json = rdir / "run.json"
    status = json.loads(run_json.read_text()).get("status") if run_json.is_file() else None
    return {
        "seed": seed,
        "kind": kind,
        "score": score,
        "wall_s": time.perf_counter() - t0,
        # The run's own verdict on its alignment: statuses under a low-confidence one are not to be trusted.
        "needs_review": status == "needs_review" or (doc is not None and needs_review(doc)),
        "alignment_error_cm": _alignment_error_cm(ev.mesh.vertices, T, oracle, bim.alpha_cm_per_bim_unit),
        "tolerances": res.tolerances.as_dict(),
        "displaced": _displaced_rows(res.elements, offsets),
    }


def _alignment_error_cm(
    V: np.ndarray, T: np.ndarray, oracle: np.ndarray, alpha: float | None
) -> float | None:
    """Median distance of the BIM's vertices under ``T`` from where the truth puts them, in cm."""
    from bim_align.align import sim3

    if alpha is None:
        return None
    s = sim3.decompose_sim3(oracle)[0]
    d = np.linalg.norm(sim3.apply(T, V) - sim3.apply(oracle, V), axis=1)
    return round(float(np.median(d)) / s * alpha, 2)


def _displaced_rows(records: list, offsets: dict[str, float]) -> list[dict[str, Any]]:
    by_id = {r.id: r for r in records}
    rows = []
    for eid, true_cm in sorted(offsets.items()):
        r = by_id.get(eid)
        d = r.deviation_cm if r else None
        rows.append(
            {
                "id": eid,
                "true_cm": round(true_cm, 2),
                "status": r.status if r else None,
                "offset_cm": d.offset if d else None,
                "se_cm": d.offset_se if d else None,
                "p": d.offset_p if d else None,
                "n_points": r.n_points if r else 0,
            }
        )
    return rows


def _rate(v: float | None, fmt: str = "{:.3f}") -> str:
    return "-" if v is None else fmt.format(v)


def summary_row(label: str, sc: StatusScore) -> str:
    dev = f"{sc.deviation_recovered}/{sc.n_displaced}" if sc.n_displaced else "-"
    return (
        f"| {label} | {sc.n_elements} | {sc.n_visible} | {_rate(sc.accuracy)} | {_rate(sc.not_built_precision)} "
        f"| {_rate(sc.not_built_recall)} | {dev} |"
    )


def main(argv: list[str] | None = None) -> int:
    from bim_align.synthetic.zoo import KINDS, VALIDATION_SEEDS

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--split",
        choices=("tuning", "validation"),
        default="tuning",
        help="validation: zoo seeds 1000-1011 (never tune on them); tuning: zoo 0-11",
    )
    ap.add_argument(
        "--zoo-seeds", type=int, nargs="+", default=None, help="these zoo seeds instead of the split"
    )
    ap.add_argument("--work", type=Path, default=Path("/tmp/bim-align-bench-progress"))
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--reuse", action="store_true", help="keep surveys and finished runs found in --work")
    ap.add_argument("--declare-bim", action="store_true", help="pass the BIM's true units and up axis")
    ap.add_argument("--json", type=Path, default=None, help="also write the per-site scores here")
    ap.add_argument(
        "--displace",
        type=int,
        default=0,
        help="generate surveys with N built elements moved 1-5 cm off the BIM",
    )
    ap.add_argument(
        "--alignment",
        choices=("run", "truth"),
        default="run",
        help="assess under the run's final alignment, or under the true one (the pipeline then stops after load-bim)",
    )
    ap.add_argument(
        "--runs", type=Path, default=None, help="finished runs: DIR/zoo<seed>/{survey,trial0|run}"
    )
    ap.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        help="progress config field=value (e.g. deviation_significance=0.01)",
    )
    ap.add_argument(
        "--in-tree",
        action="store_true",
        help="run the pipeline as python -m bim_align.cli (a worktree on PYTHONPATH)",
    )
    args = ap.parse_args(argv)
    args.progress_overrides = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.sets)}
    seeds = args.zoo_seeds or (
        list(VALIDATION_SEEDS) if args.split == "validation" else list(range(len(KINDS)))
    )
    args.work.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(f"[progress bench] {msg}", file=sys.stderr, flush=True)

    results = [run_site(s, args, log) for s in seeds]
    print(
        f"# Per-element status vs truth ({args.split if not args.zoo_seeds else 'zoo seeds'}, preset {args.preset}, "
        f"{args.alignment} alignment{f', {args.displace} displaced per site' if args.displace else ''}"
        f"{f', runs from {args.runs}' if args.runs else ''})\n"
    )
    scores = []
    for r in results:
        label = f"zoo {r['seed']} ({r['kind']})"
        if "error" in r:
            print(f"**{label}**: failed: {r['error']}\n")
            continue
        scores.append((label + (" [review]" if r["needs_review"] else ""), r["score"]))
        note = f" (alignment error {r['alignment_error_cm']} cm; systematic floor {r['tolerances']['deviation_floor']} cm)"
        print(
            confusion_markdown(
                r["score"],
                label + (" (alignment confidence low: run needs review)" if r["needs_review"] else "") + note,
            )
            + "\n"
        )
        if r["displaced"]:
            print(
                "| displaced element | true cm | status | offset cm | se cm | p | points |\n|---|---|---|---|---|---|---|"
            )
            for d in r["displaced"]:
                print(
                    f"| {d['id']} | {d['true_cm']} | {d['status']} | {d['offset_cm']} | {d['se_cm']} | {d['p']} | {d['n_points']} |"
                )
            print()
    if scores:
        print(
            "| site | elements | visible | accuracy | not_built precision | not_built recall | offsets recovered |"
        )
        print("|---|---|---|---|---|---|---|")
        for label, sc in scores:
            print(summary_row(label, sc))
        all_ = pooled([sc for _, sc in scores])
        print(summary_row("pooled", all_))
        if not all_.n_displaced:
            print("\nNo displaced elements in these surveys' truth (site.json has no bim_displaced).")
    if args.json:
        args.json.write_text(
            json.dumps(
                [
                    {k: (v.model_dump() if isinstance(v, StatusScore) else v) for k, v in r.items()}
                    for r in results
                ],
                indent=1,
            )
        )
    return 0 if scores and len(scores) == len(results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
