"""The run report: ``OUT/report.md`` and a self-contained ``OUT/report.html``.

What a site engineer reads to decide whether to trust an alignment: the survey and SfM statistics,
the 24 initial candidates, per-stage wall times, the coarse/fine optimisation curves, the paper's
Table 1 for this run (when correspondences were given) with error histograms, and the overlays.
Plots are embedded in the HTML (base64 PNG) and written beside the Markdown under ``report_files/``;
overlays are linked by paths relative to the run folder, so the folder can be moved or zipped.
A partial run (a stage failed or was not run) still gets a report that says what is missing.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bim_align.align.alignment_file import AlignmentDoc, load_alignment
from bim_align.align.sim3 import decompose_sim3, rotation_angle_deg, sim3_difference
from bim_align.artifacts import FileRef, ReportArtifact
from bim_align.errors import BimAlignError
from bim_align.evaluate import plots
from bim_align.evaluate.config import EvaluateConfig
from bim_align.evaluate.overlays import OverlayResult, bim_mesh_path, ordered_stages, write_overlays
from bim_align.evaluate.progress_report import PROGRESS_PLOTS, add_progress_section
from bim_align.evaluate.report_doc import Doc
from bim_align.run_folder import RunFolder, atomic_file

ALIGN_STAGES = ("init", "icp", "coarse_3dgs", "coarse", "fine")
REPORT_PLOTS = ("candidates.png", "stage_times.png", "history.png", "error_histograms.png", *PROGRESS_PLOTS)
"""The plots the report writes into ``report_files/`` (only these are ever replaced or removed there)."""
STAGE_TITLES = {
    "init": "Ours (initial alignment)",
    "icp": "ICP with scale",
    "coarse_3dgs": "Ours (coarse 3DGS, before its ICP polish)",
    "coarse": "Ours (coarse alignment)",
    "fine": "Ours (fine alignment)",
    "manual": "Manual baseline",
    "oracle": "Oracle (ground truth)",
}


# --- reading the run folder ---------------------------------------------------------------------------


def _read_json(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return data if isinstance(data, dict) else None


def _stat(d: dict[str, Any] | None, *keys: str) -> float | None:
    """First present of ``keys`` (e.g. 'median' or 'med') as a float."""
    if not isinstance(d, dict):
        return None
    for k in keys:
        v = d.get(k)
        if isinstance(v, (int, float)):
            return float(v)
    return None


def sfm_statistics(sfm_dir: Path) -> dict[str, Any] | None:
    """Registered images, points, mean reprojection error and track length of a COLMAP model."""
    from bim_align.io.colmap import read_sparse_model

    try:
        m = read_sparse_model(sfm_dir)
    except (BimAlignError, OSError, ValueError, RuntimeError):  # no model, or pycolmap cannot read it
        return None
    n_obs = sum(len(v) for v in m.visibility.values())
    return {
        "registered": len(m.cameras),
        "points": len(m.points),
        # COLMAP stores -1 for points whose error was never computed.
        "mean_reprojection_error_px": float(np.mean(m.errors[m.errors >= 0]))
        if np.any(m.errors >= 0)
        else None,
        "mean_track_length": n_obs / len(m.points) if len(m.points) else None,
        "image_sizes": sorted({f"{c.width}x{c.height}" for c in m.cameras.values()}),
        "camera_models": sorted({c.model for c in m.cameras.values()}),
        "names": sorted(m.cameras),
    }


def _sim3_summary(T: np.ndarray) -> tuple[float, float, float]:
    """(scale, rotation angle deg, |t|) of a similarity."""
    s, R, t = decompose_sim3(T)
    return s, rotation_angle_deg(R), float(np.linalg.norm(t))


# --- the report -------------------------------------------------------------------------------------


@dataclass
class _Sections:
    """What every section writes into: the document, the plot folder and the list of missing parts."""

    run: RunFolder
    doc: Doc
    files_dir: Path
    missing: list[str] = field(default_factory=list)

    def figure(self, name: str, png: bytes, caption: str, doc: Doc | None = None) -> None:
        _figure(self.doc if doc is None else doc, self.files_dir, self.run.root, name, png, caption)


def write_report(
    run_dir: str | Path, cfg: EvaluateConfig | None = None, *, overlays: bool = True, export: bool = True
) -> ReportArtifact:
    """Write overlays, ``aligned_bim.ply/.glb`` (when missing), ``report.md`` and ``report.html``.

    Never fails because a stage is missing: every section says what it lacks instead.
    """
    t0 = time.perf_counter()
    run = RunFolder(run_dir)
    log = _read_json(run.run_json) or {}
    cfg = cfg if cfg is not None else _saved_config(log)
    survey = _read_json(run.survey_json)
    align = load_alignment(run)
    metrics = _read_json(run.metrics_json)
    mstages = (metrics or {}).get("stages") or {}
    files_dir = run.root / "report_files"
    files_dir.mkdir(exist_ok=True)
    for name in REPORT_PLOTS:  # our plots of an earlier report that may not apply any more (nobody else's)
        (files_dir / name).unlink(missing_ok=True)
    sx = _Sections(run, Doc(), files_dir)
    _header(sx.doc, run, log)
    summary_at = len(
        sx.doc.blocks
    )  # the verdict, the list of missing parts and the progress go here at the end

    # progress first: what the site engineer came for (its own Doc, placed after the summary)
    prog = Doc()
    progress = add_progress_section(
        prog, run, files_dir, lambda d, name, png, caption: sx.figure(name, png, caption, d)
    )
    if export:
        _export_aligned_bim(sx, align)
    _survey_section(sx, survey)
    _sfm_section(sx, survey)
    _alignment_section(sx, align, mstages, log)
    _candidates_section(sx, align)
    _timings_section(sx, log)
    _provenance_section(sx, log)
    _history_section(sx, align)
    _accuracy_section(sx, mstages)
    ov = _overlays_section(sx, cfg, overlays)

    # verdict up front
    fin = _stat(
        ((mstages.get("fine") or {}).get("rmse_px") if isinstance(mstages.get("fine"), dict) else None),
        "mean",
    )
    sx.doc.blocks[summary_at:summary_at] = _summary(align, fin, progress, sx.missing).blocks + prog.blocks

    title = f"BIM-Align report: {run.root.name}"
    with atomic_file(run.report_md) as tmp:
        tmp.write_text(sx.doc.markdown())
    with atomic_file(run.report_html) as tmp:
        tmp.write_text(sx.doc.html(title))
    art = ReportArtifact(run_dir=str(run.root), overlays=[p for ps in ov.stages.values() for p in ps])
    art.add_file("report_md", run.report_md)
    art.add_file("report_html", run.report_html)
    if ov.contact_sheet:
        art.add_file("contact_sheet", run.root / ov.contact_sheet)
    for p in sorted(files_dir / name for name in REPORT_PLOTS):
        if p.is_file():
            art.files[f"plot_{p.stem}"] = FileRef.of(p, run.root)
    if run.aligned_bim_ply.is_file():
        art.add_file("aligned_bim_ply", run.aligned_bim_ply)
    art.summary = {
        "missing": sx.missing,
        "stages": list(ov.stages),
        "overlay_views": ov.views,
        "n_overlays": len(art.overlays),
        "fine_rmse_px_mean": fin,
        "progress": progress,
    }
    art.wall_s = time.perf_counter() - t0
    return art


# --- the sections, in the report's order ------------------------------------------------------------


def _saved_config(log: dict[str, Any]) -> EvaluateConfig:
    """The run's own evaluate config (run.json), so the report matches the preset it ran with."""
    saved = (log.get("config") or {}).get("evaluate") if isinstance(log.get("config"), dict) else None
    try:
        return EvaluateConfig.model_validate(saved) if isinstance(saved, dict) else EvaluateConfig()
    except ValueError:
        return EvaluateConfig()


def _header(doc: Doc, run: RunFolder, log: dict[str, Any]) -> None:
    doc.h(1, f"BIM-Align report: {run.root.name}")
    facts = [f"run folder `{run.root}`"]
    if log.get("started"):
        facts.append(f"started {log['started']}")
    cfg_log = log.get("config") if isinstance(log.get("config"), dict) else {}
    if cfg_log.get("preset"):
        facts.append(f"preset `{cfg_log['preset']}`")
    if log.get("seed") is not None:
        facts.append(f"seed {log['seed']}")
    if log.get("device"):
        facts.append(f"device `{log['device']}`")
    if log.get("run_id"):
        facts.append(
            f"run `{log['run_id']}`"
            + (f" ({log['status']})" if log.get("status") not in (None, "running") else "")
        )
    doc.p(", ".join(facts) + ".")


def _export_aligned_bim(sx: _Sections, align: AlignmentDoc | None) -> None:
    """``aligned_bim.ply/.glb`` from the final matrix, when missing or older than ``alignment.json``."""
    run = sx.run
    T_final = align.bim_to_sfm if align is not None else None
    if align is not None and T_final is None and "bim_to_sfm" in align.raw:
        sx.missing.append("aligned BIM export: bim_to_sfm in alignment.json is not a finite 4x4 matrix")
    if T_final is None or not bim_mesh_path(run.root).is_file():
        return
    from bim_align.evaluate.export import write_aligned_bim

    if (
        not run.aligned_bim_ply.is_file()
        or run.aligned_bim_ply.stat().st_mtime < run.alignment_json.stat().st_mtime
    ):
        try:
            write_aligned_bim(
                bim_mesh_path(run.root), T_final, run.aligned_bim_ply, run.aligned_bim_ply.with_suffix(".glb")
            )
        except Exception as e:  # noqa: BLE001 - any failure of the export (trimesh, disk) must not cost the report
            sx.missing.append(f"aligned BIM export failed: {e}")


def _survey_section(sx: _Sections, survey: dict[str, Any] | None) -> None:
    doc = sx.doc
    doc.h(2, "Survey")
    if survey:
        imgs = survey.get("images", [])
        sizes = sorted({f"{r.get('width')}x{r.get('height')}" for r in imgs})
        doc.bullets(
            [
                f"{len(imgs)} images from `{survey.get('image_dir', '?')}` (source: {survey.get('source', '?')})",
                f"image sizes: {', '.join(sizes) or '-'}",
                f"{len(survey.get('skipped', []))} files skipped",
                f"{len(survey.get('gps', []))} GPS fixes",
            ]
        )
        if survey.get("skipped"):
            doc.table(
                ["skipped file", "reason"], [[s.get("name"), s.get("reason")] for s in survey["skipped"][:50]]
            )
    else:
        doc.p("survey.json missing: the survey stage did not run.")
        sx.missing.append("survey.json")


def _sfm_section(sx: _Sections, survey: dict[str, Any] | None) -> None:
    doc, run = sx.doc, sx.run
    doc.h(2, "Structure from motion")
    sfm = sfm_statistics(run.sfm_dir)
    if sfm:
        total = len(survey.get("images", [])) if survey else None
        unreg = sorted({r["name"] for r in survey.get("images", [])} - set(sfm["names"])) if survey else []
        doc.table(
            [
                "registered",
                "images",
                "3D points",
                "mean reprojection error (px)",
                "mean track length",
                "camera models",
            ],
            [
                [
                    sfm["registered"],
                    total,
                    sfm["points"],
                    sfm["mean_reprojection_error_px"],
                    sfm["mean_track_length"],
                    ", ".join(sfm["camera_models"]),
                ]
            ],
        )
        if unreg:
            doc.p(
                f"Not registered ({len(unreg)}): "
                + ", ".join(unreg[:40])
                + (" ..." if len(unreg) > 40 else "")
            )
    else:
        doc.p("No readable SfM model under `sfm/`.")
        sx.missing.append("SfM model (sfm/)")


def _alignment_section(
    sx: _Sections, align: AlignmentDoc | None, mstages: dict[str, Any], log: dict[str, Any]
) -> None:
    """Each stage's similarity, its change from the stage before and, with an oracle, its error."""
    doc, run = sx.doc, sx.run
    doc.h(2, "Alignment")
    if align is not None:
        units = align.units
        doc.p(
            f"BIM units: {units.get('bim', '?')}, alpha = {units.get('alpha_cm_per_bim_unit', '?')} cm per BIM unit. "
            "Every stage matrix is the full BIM-to-SfM similarity after that stage."
        )
        stages = align.stage_entries
        oracle = mstages.get("oracle") or {}
        T_oracle = np.asarray(oracle["bim_to_sfm"], dtype=np.float64) if oracle.get("bim_to_sfm") else None
        rows = []
        prev = None
        for st in ordered_stages(stages):
            try:
                T = np.asarray(stages[st], dtype=np.float64)
                s, ang, tn = _sim3_summary(T)
                change = "-"
                if prev is not None:
                    dd = sim3_difference(T, prev)
                    change = (
                        f"{dd['rotation_deg']:.3g} deg, x{dd['scale_ratio']:.4f}, {dd['translation']:.3g}"
                    )
                row = [st, s, ang, tn, change]
                if T_oracle is not None:
                    do = sim3_difference(T, T_oracle)
                    row.append(
                        f"{do['rotation_deg']:.3g} deg, x{do['scale_ratio']:.4f}, {do['translation']:.3g}"
                    )
                rows.append(row)
                prev = T
            except (ValueError, TypeError) as e:
                rows.append(
                    [st, None, None, None, f"invalid matrix: {e}"] + ([""] if T_oracle is not None else [])
                )
        doc.table(
            [
                "stage",
                "scale s",
                "rotation (deg)",
                "translation norm (SfM units)",
                "change from previous stage",
            ]
            + (["error vs oracle (rotation, scale, translation)"] if T_oracle is not None else []),
            rows,
        )
        absent = [
            s
            for s in ALIGN_STAGES
            if s not in stages
            and not (s == "icp" and not _icp_expected(log))
            and not (s == "coarse_3dgs" and not _polish_expected(log))
        ]
        if absent:
            doc.p("Stages without a result in alignment.json: " + ", ".join(absent) + ".")
            sx.missing.extend(f"alignment stage '{s}'" for s in absent)
        if run.aligned_bim_ply.is_file():
            doc.p(
                "The aligned BIM in the SfM frame: [aligned_bim.ply](aligned_bim.ply)"
                + (
                    ", [aligned_bim.glb](aligned_bim.glb)."
                    if run.aligned_bim_ply.with_suffix(".glb").is_file()
                    else "."
                )
            )
    else:
        doc.p("alignment.json missing: no alignment stage finished.")
        sx.missing.append("alignment.json")


def _candidates_section(sx: _Sections, align: AlignmentDoc | None) -> None:
    doc = sx.doc
    doc.h(2, "Initial alignment: the 24 rotation candidates")
    cands = align.init_candidates if align is not None else []
    if cands:
        extra = [
            k
            for k in cands[0]
            if k not in ("rotation_index", "score", "chosen")
            and isinstance(cands[0][k], (int, float, str, bool))
        ][:4]
        chosen = next((int(c["rotation_index"]) for c in cands if c.get("chosen")), None)
        if chosen is None:
            chosen = int(max(cands, key=lambda c: float(c.get("score", -np.inf)))["rotation_index"])
        order = sorted(cands, key=lambda c: -float(c.get("score", -np.inf)))
        doc.table(
            ["rank", "rotation", "score", *extra, "chosen"],
            [
                [
                    i + 1,
                    c.get("rotation_index"),
                    _f(c.get("score")),
                    *[_f(c.get(k)) for k in extra],
                    "yes" if int(c.get("rotation_index", -1)) == chosen else "",
                ]
                for i, c in enumerate(order)
            ],
        )
        if len(order) > 1:
            margin = float(order[0].get("score", 0)) - float(order[1].get("score", 0))
            doc.p(
                f"{len(cands)} candidates; the best leads the runner-up by {margin:.3g}"
                + (" (a near tie: check the overlays of the initial stage)." if abs(margin) < 0.02 else ".")
            )
        search = align.init_search if align is not None else {}
        if search.get("method") == "up_yaw":
            doc.p(
                f"The matrix was chosen by the up-constrained yaw search (beyond the paper): the BIM's up axis "
                f"mapped onto the reconstruction's ({search.get('up_source', 'measured')}), yaw "
                f"{_num(search.get('yaw_deg'), '.1f')} deg, footprint score {_num(search.get('score'), '.3f')}, scale "
                f"{_num(search.get('scale'), '.6g')}; it lies {_num(search.get('rotation_to_best_candidate_deg'), '.1f')} deg from the "
                f"best of the 24 candidates below (rotation {search.get('best_candidate')}), which are kept for comparison."
            )
        png = plots.candidates_figure(cands, chosen)
        if png:
            sx.figure("candidates.png", png, "Score of each initial rotation candidate")
    else:
        doc.p("No initial candidates recorded (alignment.json lacks init_candidates).")
        sx.missing.append("initial candidates")


def _timings_section(sx: _Sections, log: dict[str, Any]) -> None:
    doc = sx.doc
    doc.h(2, "Stage wall times")
    st_log = log.get("stages") if isinstance(log.get("stages"), dict) else {}
    if st_log:
        rows, times = [], {}
        for name, rec in st_log.items():
            rec = rec if isinstance(rec, dict) else {}
            rows.append([name, rec.get("status", "?"), _f(rec.get("wall_s")), rec.get("error", "")])
            if isinstance(rec.get("wall_s"), (int, float)):
                times[name] = float(rec["wall_s"])
        total = sum(times.values())
        rows.append(["total", "", total, ""])
        doc.table(["stage", "status", "wall time (s)", "error"], rows)
        failed = [n for n, r in st_log.items() if isinstance(r, dict) and r.get("status") == "failed"]
        if failed:
            sx.missing.extend(f"stage '{n}' failed" for n in failed)
        png = plots.stage_times_figure(times)
        if png:
            sx.figure("stage_times.png", png, "Wall time of each stage")
    else:
        doc.p("run.json has no stage records.")
        sx.missing.append("stage timings (run.json)")


def _provenance_section(sx: _Sections, log: dict[str, Any]) -> None:
    """Which run produced each file."""
    doc = sx.doc
    rows = provenance_rows(log)
    if rows:
        doc.h(2, "Which run produced each file")
        doc.p(
            f"This report was written by run `{log.get('run_id')}`. A file served from cache was produced "
            "by an earlier run over the same inputs; outputs of earlier runs that this run did not produce "
            "or confirm are moved into `.stale/` when it ends."
        )
        doc.table(["file", "stage", "produced by run", "sha256"], rows)


def _history_section(sx: _Sections, align: AlignmentDoc | None) -> None:
    """The coarse and fine optimisation curves."""
    doc = sx.doc
    doc.h(2, "Coarse and fine optimisation")
    hist = align.history if align is not None else {}
    hist = {k: v for k, v in hist.items() if isinstance(v, dict)}
    png = plots.history_figure(hist)
    if png:
        doc.p(
            "Recorded: "
            + "; ".join(
                f"{k}: {', '.join(plots.history_keys_present(v)) or 'nothing usable'}"
                for k, v in hist.items()
            )
            + "."
        )
        sx.figure("history.png", png, "Loss and Sim(3) parameters against step")
    else:
        doc.p(
            "No optimisation history in alignment.json (the coarse and fine stages did not run or recorded none)."
        )
        sx.missing.append("coarse/fine optimisation history")


def _accuracy_section(sx: _Sections, mstages: dict[str, Any]) -> None:
    """The paper's Table 1 for this run, with per-image error histograms."""
    doc = sx.doc
    doc.h(2, "Accuracy (the paper's Table 1 for this run)")
    if mstages:
        rows, per_image = [], {}
        for st in ordered_stages(mstages):
            m = mstages[st] if isinstance(mstages[st], dict) else {}
            px, cm = m.get("rmse_px") or {}, m.get("rmse_cm") or {}
            rows.append(
                [
                    STAGE_TITLES.get(st, st),
                    _stat(px, "mean"),
                    _stat(px, "median", "med"),
                    _stat(px, "p95"),
                    _stat(cm, "mean"),
                    _stat(cm, "median", "med"),
                    _stat(cm, "p95"),
                    m.get("n_points"),
                ]
            )
            per_image[st] = {"px": m.get("per_image_px") or {}, "cm": m.get("per_image_cm") or {}}
        doc.table(
            [
                "method",
                "2D RMSE mean (px)",
                "2D median",
                "2D p95",
                "3D RMSE mean (cm)",
                "3D median",
                "3D p95",
                "points",
            ],
            rows,
        )
        doc.p(
            "Per-image RMSE of the annotated points, then mean, median and 95th percentile over images "
            "(2D: projection of the aligned BIM point; 3D: back-projection of the annotated pixel, in cm)."
        )
        png = plots.error_histograms_figure(per_image)
        if png:
            sx.figure("error_histograms.png", png, "Per-image RMSE per stage")
    else:
        doc.p(
            "metrics.json missing: no correspondences were given, so accuracy is not measured "
            "(run `bim-align evaluate --run DIR --correspondences FILE`)."
        )
        sx.missing.append("metrics.json (accuracy)")


def _overlays_section(sx: _Sections, cfg: EvaluateConfig, overlays: bool) -> OverlayResult:
    doc, run = sx.doc, sx.run
    doc.h(2, "Overlays")
    ov = write_overlays(run.root, cfg) if overlays else OverlayResult(missing=["overlays not requested"])
    if ov.contact_sheet:
        doc.sheet(
            ov.contact_sheet,
            "Contact sheet. Rows: the photo, then each stage's aligned BIM edges (hidden lines removed); "
            "columns: views.",
        )
    for st, paths in ov.stages.items():
        doc.gallery([(p, f"{st} {Path(p).stem}") for p in paths], f"Stage {st}: {len(paths)} views")
    if ov.missing:
        doc.bullets(ov.missing[:20])
        if not ov.stages:
            sx.missing.append("overlays")
    return ov


def _summary(
    align: AlignmentDoc | None, fin: float | None, progress: dict[str, Any], missing: list[str]
) -> Doc:
    """The verdict that goes up front: stages with a result, the final error, element counts, what is missing."""
    head = Doc()
    head.h(2, "Summary")
    lines = []
    if align is not None and align.stage_entries:
        lines.append("stages with a result: " + ", ".join(ordered_stages(align.stage_entries)))
    if fin is not None:
        lines.append(f"fine alignment 2D RMSE mean {fin:.2f} px")
    if progress["counts"]:
        lines.append("elements: " + ", ".join(f"{n} {s}" for s, n in progress["counts"].items() if n))
    lines.append("complete: nothing missing" if not missing else "missing: " + "; ".join(missing))
    head.bullets(lines)
    return head


# --- helpers ----------------------------------------------------------------------------------------


def provenance_rows(log: dict[str, Any]) -> list[list[str]]:
    """Per output file of the run (``run.json`` ``files``): file, stage, producing run, short sha256."""
    rid = log.get("run_id")
    files = log.get("files") if isinstance(log.get("files"), dict) else {}
    rows = []
    for rel, ref in sorted(files.items()):
        if not isinstance(ref, dict) or (rid and ref.get("seen") != rid):
            continue
        producer = ref.get("run_id")
        who = "this run" if producer == rid else f"`{producer}` (served from cache)"
        rows.append([f"`{rel}`", str(ref.get("stage", "?")), who, str(ref.get("sha256", ""))[:12]])
    return rows


def _num(v: Any, spec: str) -> str:
    return format(float(v), spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else "?"


def _f(v: Any) -> Any:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v


def _icp_expected(log: dict[str, Any]) -> bool:
    cfg = log.get("config") if isinstance(log.get("config"), dict) else {}
    icp = cfg.get("icp") if isinstance(cfg.get("icp"), dict) else {}
    return bool(icp.get("enabled", False))


def _polish_expected(log: dict[str, Any]) -> bool:
    cfg = log.get("config") if isinstance(log.get("config"), dict) else {}
    coarse = cfg.get("coarse") if isinstance(cfg.get("coarse"), dict) else {}
    return bool(coarse.get("icp_polish", False))


def _figure(doc: Doc, files_dir: Path, root: Path, name: str, png: bytes, caption: str) -> None:
    path = files_dir / name
    with atomic_file(path) as tmp:
        tmp.write_bytes(png)
    doc.figure(str(path.relative_to(root)), png, caption)
