"""The initial stage's edge tie-break (align/edge_tie.py) on finished run folders, against the truth.

    python3 benchmarks/edge_tie.py RUN [RUN ...] [--top 4] [--min-gain 0.03] [--json out.json]

Per run (read-only): the candidates ``alignment.json`` recorded, the tied set the stage would fit
(``initial.tied_candidates``: the chosen one and its distinct rivals within ``verify.min_margin``), and for
each the edge fit's final robust cost on the tie-break's photos (``init.edge_tie_views`` at
``init.edge_tie_long_side``), its rotation and scale error against the truth (``metrics.json``'s oracle),
and which one the rule takes. Runs whose margin is no tie print one line. Tune on zoo/generator seeds
below 1000 only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from edge_polish import run_survey  # the one reader of a finished run's survey

from bim_align.align.config import InitConfig
from bim_align.align.edge_tie import TIE_FIT, edge_tie_break, tie_views
from bim_align.align.initial import tied_candidates
from bim_align.align.sim3 import sim3_difference
from bim_align.io.bim import load_mesh_npz, run_bim_mesh_path
from bim_align.io.colmap import read_sparse_model
from bim_align.run_folder import RunFolder


def one_run(d: Path, top: int, min_gain: float) -> dict:
    run = RunFolder(d)
    doc = json.loads(run.alignment_json.read_text())
    search = doc["init_search"]
    icfg = InitConfig.model_validate(search["init_config"]) if "init_config" in search else InitConfig()
    truth = None
    if (d / "metrics.json").is_file():
        st = json.loads((d / "metrics.json").read_text())["stages"]
        truth = np.asarray(st["oracle"]["bim_to_sfm"]) if "oracle" in st else None
    recs = doc["init_candidates"]
    cands = [{"score": c["score"], "T": np.asarray(c["matrix"]), "rival": c.get("rival", True)} for c in recs]
    best = next(i for i, c in enumerate(recs) if c.get("chosen"))
    row: dict = {"run": str(d), "margin": search.get("margin"), "chosen": recs[best]["rotation_index"]}
    margin = search.get("margin")
    if margin is None or margin >= icfg.verify.min_margin:
        row["tied"] = []
        return row
    ev = search["evidence"]
    tied = tied_candidates(cands, best, np.asarray(ev["centre"]), float(ev["scale"]), icfg.verify, top)
    row["tied"] = [recs[i]["rotation_index"] for i in tied]
    if len(tied) < 2:
        return row
    cams = read_sparse_model(run.sfm_dir).cameras
    m = load_mesh_npz(run_bim_mesh_path(run.root))
    ecfg = TIE_FIT
    views = tie_views(
        cams, run_survey(d).image_dir, icfg.edge_tie_views, icfg.edge_tie_long_side, ecfg.blur_sigma_px
    )
    rec = edge_tie_break(
        np.asarray(m.vertices), np.asarray(m.faces), [(i, cands[i]["T"]) for i in tied], views, ecfg, min_gain
    )
    for r in rec["candidates"]:
        i = r["index"]
        r["candidate"], r["score"] = recs[i]["rotation_index"], recs[i]["score"]
        if truth is not None:
            diff = sim3_difference(cands[i]["T"], truth)
            r["rot_deg"], r["scale_pct"] = float(diff["rotation_deg"]), 100 * (float(diff["scale_ratio"]) - 1)
    row["tie_break"] = rec
    row["taken"] = recs[rec["chosen"]]["rotation_index"]
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--top", type=int, default=InitConfig().edge_tie_top)
    ap.add_argument("--min-gain", type=float, default=InitConfig().edge_tie_min_gain)
    ap.add_argument("--json", default="")
    args = ap.parse_args()
    rows = []
    print(
        "| run | margin | tied | candidate | verify score | rot err (deg) | scale err (%) | edge cost | taken |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for d in args.runs:
        row = one_run(Path(d), args.top, args.min_gain)
        rows.append(row)
        name, margin = Path(d).parent.name + "/" + Path(d).name, row["margin"]
        tb = row.get("tie_break")
        if not tb:
            print(
                f"| {name} | {margin:.3f} | {row['tied'] or 'no tie'} | {row['chosen']} | | | | | {row['chosen']} |"
            )
            continue
        for r in tb["candidates"]:
            mark = "**yes**" if r["candidate"] == row["taken"] else ""
            print(
                f"| {name} | {margin:.3f} | {len(tb['candidates'])} | {r['candidate']} | {r['score']:.3f} | "
                f"{r.get('rot_deg', float('nan')):.1f} | {r.get('scale_pct', float('nan')):+.1f} | {r['cost']:.4f} | "
                f"{mark} |"
            )
        print(f"|  | gain {100 * tb['gain']:.1f} % | {tb['wall_s']:.0f} s | | | | | | |")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=float))


if __name__ == "__main__":
    main()
