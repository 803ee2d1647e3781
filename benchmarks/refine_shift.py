"""The refine shift and its referees on finished run folders (read-only): does the verification vouch for the move?

    python3 benchmarks/refine_shift.py RUN [RUN ...]

Per run: fine / manual (``metrics.json``), the final level and the checks that fired as the run wrote them, the
refine shift (px) and the edge split (px) of its ``subpixel`` facts, the verification's view-by-view preference of
the photometric (3DGS) result (``confidence.photometric_result``) over the coarse result it started from
(``confidence.shift_views``: the comparison the final stage makes where the shift is not otherwise settled, here
for every run), and whether the refine shift counts with it under the default ``VerifyConfig``
(``subpixel_checks``). Tune on zoo seeds below 1000.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bim_align.align.confidence import photometric_result, shift_views, stage_verifier, subpixel_checks
from bim_align.align.config import VerifyConfig
from bim_align.artifacts import AlignmentArtifact
from bim_align.io.bim import load_mesh_npz, run_bim_mesh_path
from bim_align.io.colmap import read_sparse_model
from bim_align.run_folder import RunFolder


def one_run(d: Path, cfg: VerifyConfig) -> str:
    run = RunFolder(d)
    doc = json.loads(run.alignment_json.read_text())
    art = AlignmentArtifact.model_validate(
        {k: v for k, v in doc.items() if k in AlignmentArtifact.model_fields}
    )
    m = load_mesh_npz(run_bim_mesh_path(run.root))
    verifier = stage_verifier(
        run,
        read_sparse_model(run.sfm_dir).cameras,
        np.asarray(m.vertices, np.float64),
        np.asarray(m.faces),
        art,
    )
    conf = doc["stages_confidence"]["fine"]
    facts = dict(conf.get("subpixel", {}).get("facts", {}))
    ratio = float("nan")
    if (d / "metrics.json").is_file():
        st = json.loads((d / "metrics.json").read_text())["stages"]
        ratio = st["fine"]["rmse_px"]["mean"] / st["manual"]["rmse_px"]["mean"]
    stages = doc["stages"]
    verification = (doc.get("history", {}).get("fine") or {}).get("verification") or {}
    photo = photometric_result(np.asarray(stages["fine"], np.float64), verification)
    views = shift_views(verifier, photo, np.asarray(stages["coarse"], np.float64))
    counts = "refine_shift" in subpixel_checks({**facts, **views}, cfg)[0]
    return (
        f"| {d} | {ratio:.2f} | {conf['level']} | {', '.join(conf.get('fired', [])) or '-'} "
        f"| {facts.get('refine_shift_px', float('nan')):.2f} | {facts.get('edge_split_px', float('nan')):.3f} "
        f"| {int(views.get('refine_shift_wins', 0))} / {int(views.get('refine_shift_views', 0))}, "
        f"{views.get('refine_shift_t', float('nan')):.2f} | {'yes' if counts else 'no'} |"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="finished run folders (alignment.json with the fine stage)")
    a = ap.parse_args()
    cfg = VerifyConfig()
    print(
        "| run | fine / manual | level | fired | refine shift px | edge split px | views won, t | shift counts |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for d in a.runs:
        print(one_run(Path(d), cfg), flush=True)


if __name__ == "__main__":
    main()
