"""Per-element progress status against the truth of site-zoo surveys (issue 17).

    python3 benchmarks/progress.py --split tuning|validation [--zoo-seeds 3 15] [--work DIR] [--reuse]
                                   [--preset quick] [--declare-bim] [--json FILE]

Per site: generate the zoo survey, run the whole pipeline (``bim-align run``, which ends with the
progress stage), then print the confusion matrix of ``progress/elements.json`` against the truth in
the survey's ``site.json``: elements in ``bim_not_on_site`` are not built, those in
``bim_displaced`` (id -> displacement in metres, when the generator records one) deviate, the
rest are built. Below the matrices: accuracy over the visible elements, precision and recall of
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

from bim_align.progress.records import read_elements_json
from bim_align.progress.score import StatusScore, confusion_markdown, offset_norm_cm, pooled, score_statuses


def site_truth(site_json: dict[str, Any]) -> tuple[dict[str, str], dict[str, float]]:
    """(id -> built | deviating | not_built, id -> true displacement in cm) from a zoo ``site.json``."""
    roles = site_json.get("bim_element_roles") or {}
    if not roles:
        raise SystemExit("site.json has no bim_element_roles: not a site-zoo survey (regenerate it)")
    absent = set(site_json.get("bim_not_on_site") or [])
    displaced = {str(k): offset_norm_cm(v) for k, v in (site_json.get("bim_displaced") or {}).items()}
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


def run_site(seed: int, args: argparse.Namespace, log) -> dict[str, Any]:
    from bim_align.synthetic.zoo import generate_zoo_survey, zoo_site

    work = args.work / f"zoo{seed}"
    sdir, rdir = work / "survey", work / "run"
    t0 = time.perf_counter()
    if not (args.reuse and (sdir / "site.json").is_file()):
        log(f"zoo {seed}: making the survey")
        generate_zoo_survey(sdir, seed, preset=args.preset)
    site = json.loads((sdir / "site.json").read_text())
    elements = rdir / "progress" / "elements.json"
    if not (args.reuse and elements.is_file()):
        if rdir.exists():
            shutil.rmtree(rdir)
        cli = shutil.which("bim-align")
        cmd = ([cli] if cli else [sys.executable, "-m", "bim_align.cli"]) + [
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
        log(f"zoo {seed}: {' '.join(cmd)}")
        res = subprocess.run(cmd, check=False, capture_output=True, text=True)
        if res.returncode not in (0, 3) or not elements.is_file():
            return {
                "seed": seed,
                "kind": zoo_site(seed).kind,
                "error": f"exit {res.returncode}: " + (res.stderr or res.stdout)[-600:],
                "wall_s": time.perf_counter() - t0,
            }
    records, _meta = read_elements_json(elements)
    truth, offsets = site_truth(site)
    score = score_statuses(records, truth, offsets)
    return {
        "seed": seed,
        "kind": zoo_site(seed).kind,
        "score": score,
        "wall_s": time.perf_counter() - t0,
        "needs_review": json.loads((rdir / "run.json").read_text()).get("status") == "needs_review",
    }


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
    args = ap.parse_args(argv)
    seeds = args.zoo_seeds or (
        list(VALIDATION_SEEDS) if args.split == "validation" else list(range(len(KINDS)))
    )
    args.work.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(f"[progress bench] {msg}", file=sys.stderr, flush=True)

    results = [run_site(s, args, log) for s in seeds]
    print(
        f"# Per-element status vs truth ({args.split if not args.zoo_seeds else 'zoo seeds'}, preset {args.preset})\n"
    )
    scores = []
    for r in results:
        label = f"zoo {r['seed']} ({r['kind']})"
        if "error" in r:
            print(f"**{label}**: failed: {r['error']}\n")
            continue
        scores.append((label, r["score"]))
        print(
            confusion_markdown(r["score"], label + (" (run needs review)" if r["needs_review"] else ""))
            + "\n"
        )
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
