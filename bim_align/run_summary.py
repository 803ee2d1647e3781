"""The short table a finished command prints: stages, wall times, status, final error, where to look.

Read only from the run folder's own documents (``run.json``, ``alignment.json``, ``metrics.json``),
so it says the same after a run and for an old folder.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bim_align.align.alignment_file import confidence_of, read_alignment
from bim_align.logs import LOG_NAME

FINAL_STAGES = ("fine", "coarse", "icp", "init")
"""Alignment stages, last first: the final error is the first of these the metrics have."""


def _read(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 90 else f"{int(s // 60)} min {s % 60:02.0f} s"


def final_error(metrics: dict[str, Any] | None) -> str | None:
    """'fine: 0.39 px, 18.0 cm (mean over images)' from ``metrics.json``, or None."""
    stages = (metrics or {}).get("stages") or {}
    for name in FINAL_STAGES:
        m = stages.get(name)
        if not isinstance(m, dict):
            continue
        px = (m.get("rmse_px") or {}).get("mean")
        cm = (m.get("rmse_cm") or {}).get("mean")
        parts = [
            f"{px:.2f} px" if isinstance(px, (int, float)) else None,
            f"{cm:.1f} cm" if isinstance(cm, (int, float)) else None,
        ]
        shown = ", ".join(p for p in parts if p)
        if shown:
            return f"{name}: {shown} (2D/3D RMSE, mean over images)"
    return None


def final_confidence(alignment: dict[str, Any] | None) -> str | None:
    """'high (score 2.41)' or 'low (score 0.52): <first reason>' from ``alignment.json``, or None."""
    conf = confidence_of(alignment)
    if conf is None or "level" not in conf:
        return None
    text = str(conf["level"])
    if isinstance(conf.get("score"), (int, float)):
        text += f" (score {conf['score']:.2f})"
    reasons = conf.get("reasons") or []
    if reasons:
        text += f": {reasons[0]}" + (f" (+{len(reasons) - 1} more)" if len(reasons) > 1 else "")
    return text


def summary_lines(run_dir: str | Path) -> list[str]:
    """The summary of the run in ``run_dir`` as lines (no trailing newlines); [] when it has no run.json."""
    root = Path(run_dir)
    log = _read(root / "run.json")
    if log is None:
        return []
    stages = {k: v for k, v in (log.get("stages") or {}).items() if isinstance(v, dict)}
    width = max([len("stage"), *(len(k) for k in stages)])
    lines = [f"{'stage':<{width}}  {'status':<10}  {'wall time':>12}"]
    total = 0.0
    for name, rec in stages.items():
        wall = float(rec.get("wall_s") or 0.0)
        total += wall
        lines.append(f"{name:<{width}}  {rec.get('status', '?')!s:<10}  {_seconds(wall):>12}")
    lines.append(f"{'total':<{width}}  {'':<10}  {_seconds(total):>12}")
    lines.append("")
    status = str(log.get("status", "unknown"))
    lines.append(f"status:      {status}" + (f" ({log['error']})" if log.get("error") else ""))
    conf = final_confidence(read_alignment(root))
    if conf:
        lines.append(f"confidence:  {conf}")
    err = final_error(_read(root / "metrics.json"))
    if err:
        lines.append(f"final error: {err}")
    for label, name in (("report", "report.html"), ("log", LOG_NAME)):
        if (root / name).is_file():
            lines.append(f"{label + ':':<12} {root / name}")
    lines.append(f"{'run folder:':<12} {root}")
    return lines


__all__ = ["final_confidence", "final_error", "summary_lines"]
