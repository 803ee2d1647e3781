"""Per-element status against the truth of a generated site: confusion matrix and the issue's figures.

Truth statuses are ``built``, ``not_built`` and ``deviating`` (a generator knows which elements it
left out and which it displaced); predictions are any status. Accuracy and the ``not_built``
precision/recall are over the visible elements (prediction not ``not_visible``), as issue 17 asks.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from bim_align.progress.status import STATUSES, ElementProgress

TRUTHS: tuple[str, ...] = ("built", "deviating", "not_built")


class StatusScore(BaseModel):
    model_config = ConfigDict(extra="forbid")
    confusion: dict[str, dict[str, int]]
    """truth -> predicted status -> elements (every truth and status present, zeros included)."""
    n_elements: int
    n_visible: int
    accuracy: float | None
    """Share of the visible elements whose status equals the truth (partial counts as wrong)."""
    not_built_precision: float | None
    not_built_recall: float | None
    n_displaced: int = 0
    deviation_recovered: int = 0
    """Displaced elements whose fitted offset is within ``max(abs_tol, rel_tol * truth)`` of the truth."""
    deviation_errors_cm: list[float] = Field(default_factory=list)
    missing: list[str] = Field(default_factory=list)
    """Truth ids with no record (the loaded BIM lacked them)."""


def score_statuses(
    records: Sequence[ElementProgress],
    truth: Mapping[str, str],
    true_offset_cm: Mapping[str, float] | None = None,
    abs_tol_cm: float = 1.0,
    rel_tol: float = 0.3,
) -> StatusScore:
    """Confusion of ``records`` against ``truth`` (id -> built | deviating | not_built).

    ``true_offset_cm``: the displacement of each displaced element; its recovery is judged on the
    records' fitted offset (``deviation_cm.offset``) wherever the element was seen.
    """
    conf = {t: dict.fromkeys(STATUSES, 0) for t in TRUTHS}
    by_id = {r.id: r for r in records}
    for eid, t in truth.items():
        if t not in conf:
            raise ValueError(f"truth status {t!r} of element {eid} is not one of {TRUTHS}")
        r = by_id.get(eid)
        if r is not None:
            conf[t][r.status] += 1
    visible = [(truth[r.id], r.status) for r in records if r.id in truth and r.status != "not_visible"]
    n_vis = len(visible)
    acc = sum(t == p for t, p in visible) / n_vis if n_vis else None
    pred_nb = sum(p == "not_built" for _, p in visible)
    true_nb = sum(t == "not_built" for t, _ in visible)
    hit_nb = sum(t == p == "not_built" for t, p in visible)
    errs, recovered = [], 0
    for eid, off in (true_offset_cm or {}).items():
        r = by_id.get(eid)
        if r is None or r.status == "not_visible" or r.deviation_cm.offset is None:
            continue
        err = abs(r.deviation_cm.offset - off)
        errs.append(round(float(err), 3))
        recovered += err <= max(abs_tol_cm, rel_tol * off)
    return StatusScore(
        confusion=conf,
        n_elements=sum(1 for i in truth if i in by_id),
        n_visible=n_vis,
        accuracy=acc,
        not_built_precision=hit_nb / pred_nb if pred_nb else None,
        not_built_recall=hit_nb / true_nb if true_nb else None,
        n_displaced=len(true_offset_cm or {}),
        deviation_recovered=recovered,
        deviation_errors_cm=errs,
        missing=sorted(i for i in truth if i not in by_id),
    )


def confusion_markdown(score: StatusScore, title: str) -> str:
    """The confusion matrix as a Markdown table: one row per truth, one column per predicted status."""
    lines = [
        f"**{title}**",
        "",
        "| truth \\ status | " + " | ".join(STATUSES) + " |",
        "|---|" + "---|" * len(STATUSES),
    ]
    for t in TRUTHS:
        lines.append(f"| {t} | " + " | ".join(str(score.confusion[t][s]) for s in STATUSES) + " |")
    return "\n".join(lines)


def pooled(scores: Sequence[StatusScore]) -> StatusScore:
    """The scores of several sites as one (matrices summed, rates over all their elements)."""
    conf = {t: {s: sum(sc.confusion[t][s] for sc in scores) for s in STATUSES} for t in TRUTHS}
    vis = {t: sum(v for s, v in conf[t].items() if s != "not_visible") for t in TRUTHS}
    n_vis = sum(vis.values())
    pred_nb = sum(conf[t]["not_built"] for t in TRUTHS)
    errs = [e for sc in scores for e in sc.deviation_errors_cm]
    return StatusScore(
        confusion=conf,
        n_elements=sum(sc.n_elements for sc in scores),
        n_visible=n_vis,
        accuracy=(sum(conf[t][t] for t in TRUTHS) / n_vis) if n_vis else None,
        not_built_precision=conf["not_built"]["not_built"] / pred_nb if pred_nb else None,
        not_built_recall=conf["not_built"]["not_built"] / vis["not_built"] if vis["not_built"] else None,
        n_displaced=sum(sc.n_displaced for sc in scores),
        deviation_recovered=sum(sc.deviation_recovered for sc in scores),
        deviation_errors_cm=errs,
        missing=[m for sc in scores for m in sc.missing],
    )


def offset_norm_cm(vector_m: Sequence[float]) -> float:
    return float(np.linalg.norm(np.asarray(vector_m, dtype=np.float64)) * 100.0)
