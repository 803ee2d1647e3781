"""The edge polish (align/edge_fit.py) on finished run folders: fine px before/after against the manual baseline.

    python3 benchmarks/edge_polish.py RUN:CORRESPONDENCES [RUN:CORRESPONDENCES ...] [--start fine|oracle]
        [--split] [--config '{"radii_px": [3, 1.5, 0.75]}'] [--true-cameras] [--by-kind]

Per run (read-only): the edge fit from the run's ``--start`` matrix (``fine``: the 3DGS fine result;
``oracle``: the truth from metrics.json, to see the fit's own bias), on the fine stage's views at the
working size (long side 1024) with the priors' dense depth, and the project's px metric
(``evaluate.metrics.evaluate``) of the start, the fitted pose and the manual baseline; the shift
between them in the photos, the fit's time, and with ``--split`` the even/odd split-view agreement
(``split_view_agreement``). Tune on generator/zoo seeds below 1000 only. Prints a markdown table.

``--true-cameras`` (generated surveys: the correspondences' folder is the survey, with ``site.json``,
``cameras.json`` and ``depth/``) measures the fit alone, without SfM: the survey's true cameras, the
generator's BIM -> world truth, and the rendered depth for the occlusion tests; ``--start`` names the run's
pose whose error against the oracle is carried over to the truth (``oracle``: the truth itself), so a perfect
fit scores 0 px and the manual baseline is that of the survey's own pairs.

``--by-kind`` prints instead, per run and search radius, the photo's edges found from the start pose per kind
of BIM image edge (silhouette, depth jump, crease; ``edge_fit.offsets_by_kind``): how many and the median
offset of those within Tukey's constant, positive towards the background or the farther surface. With
``--true-cameras --start oracle`` it is the detector's own bias at the truth, kind by kind.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bim_align.align.confidence import pose_shift_px
from bim_align.align.config import EdgeFitConfig
from bim_align.align.edge_fit import (
    edge_samples,
    edge_views,
    fit_edges,
    offsets_by_kind,
    split_view_agreement,
    tukey_c,
)
from bim_align.align.sim3 import apply as sim3_apply
from bim_align.align.views import load_views
from bim_align.artifacts import SurveyArtifact
from bim_align.evaluate.metrics import evaluate
from bim_align.io.bim import load_mesh_npz, run_bim_mesh_path
from bim_align.io.colmap import read_sparse_model
from bim_align.io.correspondences import load_correspondences
from bim_align.run_folder import RunFolder


def run_survey(d: Path) -> SurveyArtifact:
    """A finished run folder's survey artifact (``survey.json``; older benchmark folders: ``arts.json``)."""
    if (d / "survey.json").is_file():
        return SurveyArtifact.model_validate_json((d / "survey.json").read_text())
    # benchmark run folders keep their artifacts in arts.json
    return SurveyArtifact.model_validate(json.loads((d / "arts.json").read_text())["survey"])


def one_run(
    d: Path,
    corr_path: Path,
    cfg: EdgeFitConfig,
    start: str,
    split: bool,
    true_cameras: bool = False,
    by_kind: bool = False,
) -> dict:
    run = RunFolder(d)
    doc = json.loads(run.alignment_json.read_text())
    m = load_mesh_npz(run_bim_mesh_path(run.root))
    V, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces)
    if start in doc["stages"]:
        T0 = np.asarray(doc["stages"][start], np.float64)
    else:
        T0 = np.asarray(json.loads((d / "metrics.json").read_text())["stages"][start]["bim_to_sfm"])
    if true_cameras:
        from bim_align.align.views import views_from_synthetic
        from bim_align.synthetic import load_survey

        sv = load_survey(corr_path.parent)
        cams = sv.cameras
        oracle = np.asarray(json.loads((d / "metrics.json").read_text())["stages"]["oracle"]["bim_to_sfm"])
        truth = np.asarray(sv.site["bim_to_world"], np.float64)
        T0 = truth @ np.linalg.inv(oracle) @ T0  # the start's error against the truth, in the world frame
        views = views_from_synthetic(sv)  # true cameras, photos, inverse depth from the rendered depth
    else:
        cams = read_sparse_model(run.sfm_dir).cameras
        views, _ = load_views(
            cams, run_survey(d).image_dir, None, run.priors_dir / "depth", max_long_side=1024
        )
    t0 = time.perf_counter()
    evs = edge_views(views, cfg.blur_sigma_px)
    S = edge_samples(V, F, cfg)
    if by_kind:
        rows = []
        for radius in cfg.radii_px:
            c = tukey_c(cfg, radius)
            for kind, off in offsets_by_kind(evs, S, T0, V, F, cfg, radius).items():
                inl = off[np.abs(off) < c]
                med = float(np.median(inl)) if len(inl) else float("nan")
                rows.append({"radius": radius, "kind": kind, "matches": len(off), "median_px": med})
        return {"run": str(d), "by_kind": rows}
    T1, rec = fit_edges(V, F, T0, evs, cfg, S)
    wall = time.perf_counter() - t0
    met, _ = evaluate(cams, load_correspondences(corr_path), {"start": T0, "edge": T1}, None, None)
    man = met["manual"].rmse_px["mean"]
    row = {
        "run": str(d),
        "start_px": met["start"].rmse_px["mean"],
        "edge_px": met["edge"].rmse_px["mean"],
        "manual_px": man,
        "shift_px": pose_shift_px(T0, T1, sim3_apply(T0, S.points), [e.camera for e in evs]),
        "inlier_rms_px": rec["inlier_rms_px"],
        "wall_s": wall,
        "level_before": (doc.get("stages_confidence") or {}).get("fine", {}).get("level"),
    }
    if split:
        row["split_px"] = split_view_agreement(V, F, T1, evs, cfg, S)
    row["ratio_start"], row["ratio_edge"] = row["start_px"] / man, row["edge_px"] / man
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="RUN_FOLDER:CORRESPONDENCES_JSON")
    ap.add_argument("--start", default="fine")
    ap.add_argument("--split", action="store_true")
    ap.add_argument("--config", default="{}", help="EdgeFitConfig fields as JSON")
    ap.add_argument(
        "--true-cameras",
        action="store_true",
        help="the survey's true cameras and truth instead of SfM (the fit's own floor; generated surveys)",
    )
    ap.add_argument(
        "--by-kind",
        action="store_true",
        help="the edges found from the start per kind of BIM image edge (the detector's bias), no fit",
    )
    a = ap.parse_args()
    cfg = EdgeFitConfig(**json.loads(a.config))
    if a.by_kind:
        print("| run | radius (px) | kind | matches | median offset (px, + towards the far side) |")
        print("|---|---|---|---|---|")
        for spec in a.runs:
            d, c = spec.rsplit(":", 1)
            r = one_run(Path(d), Path(c), cfg, a.start, False, a.true_cameras, by_kind=True)
            for row in r["by_kind"]:
                print(
                    f"| {r['run']} | {row['radius']:g} | {row['kind']} | {row['matches']} | {row['median_px']:+.3f} |",
                    flush=True,
                )
        return
    cols = [
        "start_px",
        "edge_px",
        "manual_px",
        "ratio_start",
        "ratio_edge",
        "shift_px",
        "inlier_rms_px",
        "wall_s",
    ]
    cols += ["split_px"] if a.split else []
    print("| run | " + " | ".join(cols) + " | level before |")
    print("|---" * (len(cols) + 2) + "|")
    for spec in a.runs:
        d, c = spec.rsplit(":", 1)
        r = one_run(Path(d), Path(c), cfg, a.start, a.split, a.true_cameras)
        print(
            f"| {r['run']} | " + " | ".join(f"{r[k]:.3f}" for k in cols) + f" | {r['level_before']} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
