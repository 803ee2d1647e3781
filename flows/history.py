"""Run history in the Prefect UI: report, per-stage tables, overlay links and progress, keyed per site;
the site's element progress over its surveys (``publish_site_progress``).

Artifact keys are ``<site>-<what>`` (lowercase, dashes), so the UI's Artifacts page lists every
survey of a site as versions of the same few keys.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any
from uuid import UUID

from prefect.artifacts import (
    create_link_artifact,
    create_markdown_artifact,
    create_progress_artifact,
    create_table_artifact,
    update_progress_artifact,
)

from bim_align.sites import SurveySummary, changes_table_rows, progress_table_rows, slug

MAX_OVERLAY_LINKS = 12


def artifact_key(site: str | None, out: str | Path) -> str:
    """The key prefix of a run's artifacts: the site id, else the run folder's name."""
    return slug(site) if site else slug(Path(out).resolve().name)


def metrics_rows(metrics_json: Path) -> list[dict[str, Any]]:
    """One row per alignment stage of ``metrics.json``: 2D (px) and 3D (cm) RMSE over images."""
    if not metrics_json.is_file():
        return []
    data = json.loads(metrics_json.read_text())
    rows = []
    for stage, m in (data.get("stages") or {}).items():
        px, cm = m.get("rmse_px") or {}, m.get("rmse_cm") or {}
        rows.append(
            {
                "stage": stage,
                "px_mean": px.get("mean"),
                "px_median": px.get("median"),
                "px_p95": px.get("p95"),
                "cm_mean": cm.get("mean"),
                "cm_median": cm.get("median"),
                "points": m.get("n_points"),
            }
        )
    return rows


def run_summary_markdown(result: dict[str, Any], run_dir: Path) -> str:
    """A markdown summary of one flow run: stages, the survey's skipped files, the report if any."""
    lines = [f"# BIM-Align run `{run_dir.name}`", "", f"Run folder: `{run_dir}`", ""]
    if result.get("site"):
        lines += [f"Site: **{result['site']}**", ""]
    if result.get("scale") is not None:
        lines += [f"Final scale (SfM units per BIM unit): **{result['scale']:.6g}**", ""]
    lines += ["| stage | status | wall (s) |", "|---|---|---|"]
    for name, st in result.get("stages", {}).items():
        lines.append(f"| {name} | {st['status']} | {st['wall_s']:.2f} |")
    skipped = result.get("skipped") or []
    if skipped:
        lines += ["", f"## {len(skipped)} file(s) skipped", ""]
        lines += [f"- `{s['name']}`: {s['reason']}" for s in skipped]
    report = run_dir / "report.md"
    if report.is_file():
        lines += ["", "---", "", report.read_text()]
    return "\n".join(lines) + "\n"


def publish_run(result: dict[str, Any], run_dir: Path, key: str) -> dict[str, str]:
    """Create the run's artifacts (markdown report, stage table, metrics table, overlay links)."""
    ids: dict[str, str] = {}
    ids["report"] = str(
        create_markdown_artifact(
            run_summary_markdown(result, run_dir),
            key=f"{key}-report",
            description=f"BIM-Align run {run_dir.name}",
        )
    )
    stage_rows = [
        {
            "stage": n,
            "status": s["status"],
            "wall_s": round(s["wall_s"], 3),
            **{k: v for k, v in (s.get("summary") or {}).items() if isinstance(v, (int, float, str))},
        }
        for n, s in result.get("stages", {}).items()
    ]
    if stage_rows:
        # A table artifact wants the same columns in every row.
        cols = sorted(
            {c for r in stage_rows for c in r}, key=lambda c: (c not in ("stage", "status", "wall_s"), c)
        )
        ids["stages"] = str(
            create_table_artifact(
                [{c: r.get(c) for c in cols} for r in stage_rows],
                key=f"{key}-stages",
                description="per-stage status and wall time",
            )
        )
    rows = metrics_rows(run_dir / "metrics.json")
    if rows:
        ids["metrics"] = str(
            create_table_artifact(
                rows, key=f"{key}-metrics", description="reprojection RMSE per alignment stage"
            )
        )
    ids.update(_publish_overlays(run_dir, key))
    return ids


def overlay_files(run_dir: Path) -> tuple[Path | None, list[tuple[str, Path]]]:
    """The run's contact sheet (or None) and (stage, first overlay image) per stage folder of ``overlays/``."""
    root = run_dir / "overlays"
    if not root.is_dir():
        return None, []
    sheet = next((p for p in (root / "contact_sheet.jpg", root / "contact_sheet.png") if p.is_file()), None)
    stages = []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        first = next(iter(sorted([*d.glob("*.jpg"), *d.glob("*.png")])), None)
        if first is not None:
            stages.append((d.name, first))
    return sheet, stages[:MAX_OVERLAY_LINKS]


def _publish_overlays(run_dir: Path, key: str) -> dict[str, str]:
    """The contact sheet as image markdown (the UI shows it) and one link per stage's overlays."""
    ids: dict[str, str] = {}
    sheet, stages = overlay_files(run_dir)
    if sheet is not None:
        ids["contact_sheet"] = str(
            create_markdown_artifact(
                f"![contact sheet: the photo and every stage]({sheet.resolve().as_uri()})",
                key=f"{key}-overlays",
                description=f"overlays of run {run_dir.name}",
            )
        )
    for i, (stage, first) in enumerate(stages):
        create_link_artifact(
            first.parent.resolve().as_uri(),
            link_text=f"{stage} overlays ({first.name} first)",
            key=f"{key}-overlay-{i}",
            description=f"overlays of stage {stage} of run {run_dir.name}",
        )
    if stages:
        ids["overlays"] = str(len(stages))
    return ids


def publish_site_progress(site_id: str, rows: list[SurveySummary]) -> dict[str, str]:
    """The site's progress over time as table artifacts: ``<site>-progress`` (counts per status per
    survey) and ``<site>-progress-changes`` (every element whose status changed, per survey)."""
    ids: dict[str, str] = {}
    counts = progress_table_rows(rows)
    if counts:
        ids["progress"] = str(
            create_table_artifact(
                counts,
                key=f"{slug(site_id)}-progress",
                description=f"elements per status per survey of {site_id}",
            )
        )
    changes = changes_table_rows(rows)
    if changes:
        ids["changes"] = str(
            create_table_artifact(
                changes,
                key=f"{slug(site_id)}-progress-changes",
                description=f"elements of {site_id} whose status changed since the previous survey",
            )
        )
    return ids


class FlowProgress:
    """A progress artifact for the whole flow, advanced after each stage."""

    def __init__(self, key: str, total: int):
        self.total = max(total, 1)
        self.done = 0
        self.id: UUID = create_progress_artifact(0.0, key=f"{key}-progress", description="survey flow")

    def advance(self, stage: str) -> None:
        self.done += 1
        update_progress_artifact(
            self.id,
            100.0 * min(self.done, self.total) / self.total,
            description=f"finished {stage} ({self.done}/{self.total})",
        )
