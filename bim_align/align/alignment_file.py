"""``alignment.json``: the one reader and writer (the format is in ARCHITECTURE.md).

Every alignment stage writes through ``write_alignment``: the initial stage starts the file afresh
(later stages' results no longer apply), the others merge into it (``stages``, ``history`` and
``stages_confidence`` per stage; the rest replaced). Each write adds ``sfm_to_bim``, the inverse of
``bim_to_sfm``, and the top-level ``confidence`` of the latest stage. Readers (metrics, overlays,
report, the site summary) use ``read_alignment``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from bim_align.align import sim3
from bim_align.artifacts import AlignmentArtifact
from bim_align.run_folder import RunFolder, write_json_atomic

_PER_STAGE = ("stages", "history", "stages_confidence")


def alignment_path(run: RunFolder | str | Path) -> Path:
    """The file of a run folder (or the path itself when given a ``.json`` file)."""
    if isinstance(run, RunFolder):
        return run.alignment_json
    p = Path(run)
    return p if p.suffix == ".json" else RunFolder(p).alignment_json


def read_alignment(run: RunFolder | str | Path) -> dict[str, Any] | None:
    """The document as written (matrices as nested lists), or None when it is missing or unreadable."""
    p = alignment_path(run)
    if not p.is_file():
        return None
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return doc if isinstance(doc, dict) else None


def stage_matrices(doc: dict[str, Any] | None) -> dict[str, np.ndarray]:
    """Each stage's 4x4 BIM -> SfM matrix, in the file's order (invalid entries left out)."""
    out: dict[str, np.ndarray] = {}
    for k, v in ((doc or {}).get("stages") or {}).items():
        M = np.asarray(v, dtype=np.float64)
        if M.shape == (4, 4) and np.isfinite(M).all():
            out[k] = M
    return out


def final_matrix(doc: dict[str, Any] | None) -> np.ndarray | None:
    """``bim_to_sfm`` as a 4x4 array, or None."""
    M = np.asarray((doc or {}).get("bim_to_sfm", []), dtype=np.float64)
    return M if M.shape == (4, 4) and np.isfinite(M).all() else None


def confidence_of(doc: dict[str, Any] | None, stage: str | None = None) -> dict[str, Any] | None:
    """The final ``confidence`` (or one stage's), or None when the file has none."""
    if stage is None:
        c = (doc or {}).get("confidence")
    else:
        c = ((doc or {}).get("stages_confidence") or {}).get(stage)
    return c if isinstance(c, dict) else None


def _inverse(T: Any) -> list[list[float]] | None:
    try:
        return sim3.invert_sim3(np.asarray(T, np.float64)).tolist()
    except (ValueError, TypeError):
        return None


def write_alignment(run: RunFolder, art: AlignmentArtifact, stage: str, fresh: bool = False,
                    extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``art`` (the alignment after ``stage``) into the run's ``alignment.json``; returns the document.

    ``fresh`` (the initial stage) starts a new file; otherwise per-stage entries merge into the
    existing one. The stage's confidence comes from ``art.summary["stages_confidence"][stage]`` and
    becomes the top-level one when the stage's matrix is ``bim_to_sfm``.
    """
    doc: dict[str, Any] = {} if fresh else (read_alignment(run) or {})
    new = {"bim_to_sfm": art.bim_to_sfm, "stages": art.stages, "scale": art.scale, "units": art.units,
           "init_candidates": [c.model_dump() for c in art.init_candidates], "init_search": art.init_search,
           "history": art.history, "stages_confidence": art.summary.get("stages_confidence") or {}}
    for key, value in new.items():
        if key in _PER_STAGE:
            doc[key] = {**(doc.get(key) or {}), **(value or {})}
        elif key in ("init_candidates", "init_search", "units") and not value and doc.get(key):
            continue  # an artifact that lost them (an old cached one) does not erase the file's
        else:
            doc[key] = value
    doc["sfm_to_bim"] = _inverse(doc["bim_to_sfm"])
    # The top-level confidence belongs to bim_to_sfm: a peer stage (ICP not chained) leaves it alone.
    conf = (doc.get("stages_confidence") or {}).get(stage)
    current = np.asarray(doc["bim_to_sfm"], np.float64)
    if conf is not None and np.array_equal(np.asarray((doc.get("stages") or {}).get(stage, []), np.float64), current):
        doc["confidence"] = {**conf, "stage": stage}
    doc.update(extra or {})
    write_json_atomic(run.alignment_json, doc)
    return doc
