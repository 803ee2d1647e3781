"""History across a site's surveys: the per-site summary table and the element changes between surveys."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from bim_align.align.alignment_file import load_alignment
from bim_align.progress.history import StatusChange, status_changes
from bim_align.progress.records import read_elements_json, status_counts
from bim_align.progress.status import STATUSES, ElementProgress
from bim_align.sites.registry import (
    CLAIM_MARKER,
    COMPLETE_MARKER,
    FAILED_MARKER,
    PROCESSED_MARKER,
    SiteRegistry,
    read_marker,
    run_identity,
)


class SurveySummary(BaseModel):
    model_config = ConfigDict(extra="forbid")
    survey: str
    status: str
    """'processed', 'superseded' (a later version of the upload is processed), 'running', 'failed', 'pending'."""
    upload: str | None = None
    """The upload folder this run folder processed (differs from ``survey`` for versions 2 and later)."""
    version: int = 1
    completeness: str | None = None
    """'marker' or 'quiet_time' (no .complete marker: the upload may have been partial)."""
    processed_at: str | None = None
    images: int | None = None
    scale: float | None = None
    stages: dict[str, str] = Field(default_factory=dict)
    """Stage -> status from run.json."""
    rmse_px: dict[str, float] = Field(default_factory=dict)
    """Stage -> mean 2D RMSE (px), when metrics exist."""
    rmse_cm: dict[str, float] = Field(default_factory=dict)
    """Stage -> mean 3D RMSE (cm), when metrics exist."""
    survey_date: str | None = None
    """The survey's date as the progress stage found it (its earliest photo)."""
    progress: dict[str, int] = Field(default_factory=dict)
    """Status -> number of BIM elements (``progress/elements.json``); empty without a progress stage."""
    progress_provisional: bool = False
    """The statuses were measured under a low-confidence alignment (``progress/elements.json``
    ``alignment_confidence``): listed, but never the reference for a later survey's changes."""
    compared_with: str | None = None
    """The earlier survey ``changed`` is measured against: the last processed one with progress before it
    whose statuses are not provisional."""
    changed: list[StatusChange] = Field(default_factory=list)
    """Elements whose status differs from ``compared_with``'s."""


def _progress_records(run_dir: Path) -> tuple[list[ElementProgress], dict[str, Any]] | None:
    p = run_dir / "progress" / "elements.json"
    if not p.is_file():
        return None
    try:
        return read_elements_json(p)
    except (OSError, ValueError, KeyError):
        return None


def summarize_site(registry: SiteRegistry, site_id: str) -> list[SurveySummary]:
    """One row per survey run folder of the site (earlier results stay; this reads them all).

    With the progress stage's records, each row counts its elements per status and lists those
    whose status changed since the previous processed survey with records (superseded and failed
    runs are never the reference).
    """
    site_dir = registry.site_dir(site_id)
    rows: list[SurveySummary] = []
    progress: dict[str, list[ElementProgress]] = {}
    for d in (
        sorted(p for p in site_dir.iterdir() if p.is_dir() and not p.name.startswith("."))
        if site_dir.is_dir()
        else []
    ):
        log = read_marker(d / "run.json")
        stages = {k: str(v.get("status")) for k, v in (log.get("stages") or {}).items()}
        done = read_marker(d / PROCESSED_MARKER)
        if done:
            status = "processed"
        elif (d / FAILED_MARKER).is_file() or any(s == "failed" for s in stages.values()):
            status = "failed"
        elif (d / CLAIM_MARKER).exists():
            status = "running"
        else:
            status = "pending"
        align = load_alignment(d / "alignment.json")
        metrics = read_marker(d / "metrics.json")
        survey = read_marker(d / "survey.json")
        px, cm = {}, {}
        for stage, m in (metrics.get("stages") or {}).items():
            if isinstance(m, dict):
                if "mean" in (m.get("rmse_px") or {}):
                    px[stage] = float(m["rmse_px"]["mean"])
                if "mean" in (m.get("rmse_cm") or {}):
                    cm[stage] = float(m["rmse_cm"]["mean"])
        ident = run_identity(d)
        prog = _progress_records(d)
        if prog is not None:
            progress[d.name] = prog[0]
        rows.append(
            SurveySummary(
                survey=d.name,
                status=status,
                upload=ident.get("survey", d.name),
                version=int(ident.get("version", 1)),
                completeness=done.get("completeness"),
                processed_at=done.get("at"),
                images=len(survey["images"]) if isinstance(survey.get("images"), list) else None,
                scale=align.scale if align else None,
                stages=stages,
                rmse_px=px,
                rmse_cm=cm,
                survey_date=(prog[1].get("survey_date") if prog else None),
                progress=status_counts(prog[0]) if prog else {},
                progress_provisional=bool(
                    prog and (prog[1].get("alignment_confidence") or {}).get("statuses_provisional")
                ),
            )
        )
    latest: dict[str, int] = {}
    for r in rows:
        if r.status == "processed":
            latest[r.upload or r.survey] = max(latest.get(r.upload or r.survey, 0), r.version)
    for r in rows:
        if r.status == "processed" and r.version < latest[r.upload or r.survey]:
            r.status = "superseded"
    reference: str | None = None
    for r in rows:
        if r.survey in progress and reference is not None:
            r.compared_with = reference
            r.changed = status_changes(progress[reference], progress[r.survey])
        # A survey whose statuses are provisional (low-confidence alignment) is never the reference.
        if r.status == "processed" and r.survey in progress and not r.progress_provisional:
            reference = r.survey
    return rows


MAX_CHANGES_LISTED = 100
"""Changed elements listed per survey in summary.md at most (summary.json has them all)."""


def summary_markdown(site_id: str, rows: list[SurveySummary]) -> str:
    """A table of a site's surveys: status, images, scale, the final stage's errors, the element
    counts per status and how many changed; then, per survey, the elements whose status changed."""
    lines = [
        f"# Site {site_id}: {len(rows)} survey(s)",
        "",
        "| survey | status | processed | images | scale | final stage | 2D RMSE (px) | 3D RMSE (cm) | "
        + " | ".join(STATUSES)
        + " | changed |",
        "|---|---|---|---|---|---|---|---|" + "---|" * (len(STATUSES) + 1),
    ]
    for r in rows:
        final = next((s for s in ("fine", "coarse", "icp", "init") if s in r.rmse_px), None)
        px = f"{r.rmse_px[final]:.2f}" if final else "-"
        cm = f"{r.rmse_cm[final]:.2f}" if final and final in r.rmse_cm else "-"
        scale = f"{r.scale:.6g}" if r.scale is not None else "-"
        counts = " | ".join(str(r.progress.get(s, 0)) if r.progress else "-" for s in STATUSES)
        changed = str(len(r.changed)) if r.compared_with else "-"
        lines.append(
            f"| {r.survey} | {r.status} | {r.processed_at or '-'} | {r.images if r.images is not None else '-'}"
            f" | {scale} | {final or '-'} | {px} | {cm} | {counts} | {changed} |"
        )
    for r in rows:
        if not r.compared_with:
            continue
        lines += ["", f"## {r.survey}: {len(r.changed)} element(s) changed since {r.compared_with}"]
        if r.progress_provisional:
            lines += ["", "Provisional: this survey's alignment confidence is low; check it before acting."]
        if r.changed:
            lines += ["", "| element | id | storey | before | after |", "|---|---|---|---|---|"]
            lines += [
                f"| {c.name or '-'} | {c.id} | {c.storey or '-'} | {c.before or '(not in the BIM)'} | "
                f"{c.after or '(not in the BIM)'} |"
                for c in r.changed[:MAX_CHANGES_LISTED]
            ]
            if len(r.changed) > MAX_CHANGES_LISTED:
                lines.append(f"\n... and {len(r.changed) - MAX_CHANGES_LISTED} more in summary.json.")
    quiet = [r.survey for r in rows if r.completeness == "quiet_time"]
    if quiet:
        lines += [
            "",
            f"Taken as complete by quiet time, with no {COMPLETE_MARKER} marker (check they are whole): "
            + ", ".join(quiet),
        ]
    return "\n".join(lines) + "\n"


def progress_table_rows(rows: list[SurveySummary]) -> list[dict[str, Any]]:
    """Per survey with progress records: its date, the count of each status and how many changed."""
    return [
        {
            "survey": r.survey,
            "status": r.status,
            "survey_date": r.survey_date,
            **{s: r.progress.get(s, 0) for s in STATUSES},
            "compared_with": r.compared_with,
            "changed": len(r.changed) if r.compared_with else None,
        }
        for r in rows
        if r.progress
    ]


def changes_table_rows(rows: list[SurveySummary]) -> list[dict[str, Any]]:
    """One row per element whose status changed, per survey (the site's table of changes)."""
    return [
        {
            "survey": r.survey,
            "compared_with": r.compared_with,
            "element": c.name,
            "id": c.id,
            "ifc_class": c.ifc_class,
            "storey": c.storey,
            "before": c.before,
            "after": c.after,
        }
        for r in rows
        for c in r.changed
    ]


def write_site_summary(registry: SiteRegistry, site_id: str) -> Path:
    """``runs/<site>/summary.md`` and ``summary.json``; returns the markdown path."""
    rows = summarize_site(registry, site_id)
    d = registry.site_dir(site_id)
    d.mkdir(parents=True, exist_ok=True)
    (d / "summary.json").write_text(json.dumps([r.model_dump(mode="json") for r in rows], indent=2))
    md = d / "summary.md"
    md.write_text(summary_markdown(site_id, rows))
    return md
