"""``alignment.json``: the one reader and writer (the format is in ARCHITECTURE.md).

Every alignment stage writes through ``write_alignment``: the initial stage starts the file afresh
(later stages' results no longer apply), the others merge into it (``stages``, ``history`` and
``stages_confidence`` per stage; the rest replaced). Each write adds ``sfm_to_bim``, the inverse of
``bim_to_sfm``, and the top-level ``confidence`` of the latest stage. Readers (metrics, overlays,
report, the site summary, the run summary, ``RunFolder.finish``) use ``read_alignment`` or its
typed view ``load_alignment``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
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
    except (OSError, ValueError):  # ValueError: bad JSON, and bytes that are not UTF-8
        return None
    return doc if isinstance(doc, dict) else None


def _matrix(v: Any) -> np.ndarray | None:
    """``v`` as a finite 4x4 float array, or None (strings, ragged lists and NaNs included)."""
    try:
        M = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return M if M.shape == (4, 4) and np.isfinite(M).all() else None


def stage_matrices(doc: dict[str, Any] | None) -> dict[str, np.ndarray]:
    """Each stage's 4x4 BIM -> SfM matrix, in the file's order (invalid entries left out)."""
    stages = (doc or {}).get("stages")
    out: dict[str, np.ndarray] = {}
    for k, v in stages.items() if isinstance(stages, dict) else ():
        M = _matrix(v)
        if M is not None:
            out[k] = M
    return out


def final_matrix(doc: dict[str, Any] | None) -> np.ndarray | None:
    """``bim_to_sfm`` as a 4x4 array, or None."""
    return _matrix((doc or {}).get("bim_to_sfm"))


def confidence_of(doc: dict[str, Any] | None, stage: str | None = None) -> dict[str, Any] | None:
    """The final ``confidence`` (or one stage's), or None when the file has none."""
    if stage is None:
        c = (doc or {}).get("confidence")
    else:
        c = ((doc or {}).get("stages_confidence") or {}).get(stage)
    return c if isinstance(c, dict) else None


@dataclass(frozen=True)
class AlignmentDoc:
    """``alignment.json`` as read, with typed access to what its readers use; ``raw`` is the document itself.

    Nothing is validated on reading: a field that is missing or of the wrong type reads as empty
    (None, {} or []), so a damaged file still yields a report that says what is missing.
    """

    raw: dict[str, Any]

    @property
    def bim_to_sfm(self) -> np.ndarray | None:
        """The final BIM -> SfM 4x4 similarity, or None when absent or not a finite 4x4 matrix."""
        return final_matrix(self.raw)

    @property
    def stages(self) -> dict[str, np.ndarray]:
        """Each stage's valid 4x4 matrix, in the file's order."""
        return stage_matrices(self.raw)

    @property
    def stage_entries(self) -> dict[str, Any]:
        """``stages`` as written, invalid entries included (a report lists those as invalid)."""
        return self._dict("stages")

    @property
    def scale(self) -> float | None:
        v = self.raw.get("scale")
        return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    @property
    def units(self) -> dict[str, Any]:
        return self._dict("units")

    @property
    def confidence(self) -> dict[str, Any] | None:
        """The final alignment's confidence (``level``, ``score``, ``reasons``, ``stage``), or None."""
        return confidence_of(self.raw)

    @property
    def init_candidates(self) -> list[dict[str, Any]]:
        v = self.raw.get("init_candidates")
        return [c for c in v if isinstance(c, dict)] if isinstance(v, list) else []

    @property
    def init_search(self) -> dict[str, Any]:
        return self._dict("init_search")

    @property
    def history(self) -> dict[str, Any]:
        return self._dict("history")

    def _dict(self, key: str) -> dict[str, Any]:
        v = self.raw.get(key)
        return v if isinstance(v, dict) else {}


def load_alignment(run: RunFolder | str | Path) -> AlignmentDoc | None:
    """``read_alignment`` as an ``AlignmentDoc``; None when the file is missing or unreadable."""
    doc = read_alignment(run)
    return AlignmentDoc(doc) if doc is not None else None


def _inverse(T: Any) -> list[list[float]] | None:
    try:
        return sim3.invert_sim3(np.asarray(T, np.float64)).tolist()
    except (ValueError, TypeError):
        return None


def write_alignment(
    run: RunFolder,
    art: AlignmentArtifact,
    stage: str,
    fresh: bool = False,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Write ``art`` (the alignment after ``stage``) into the run's ``alignment.json``; returns the document.

    ``fresh`` (the initial stage) starts a new file; otherwise per-stage entries merge into the
    existing one. The stage's confidence comes from ``art.summary["stages_confidence"][stage]`` and
    becomes the top-level one when the stage's matrix is ``bim_to_sfm``.
    """
    doc: dict[str, Any] = {} if fresh else (read_alignment(run) or {})
    new = {
        "bim_to_sfm": art.bim_to_sfm,
        "stages": art.stages,
        "scale": art.scale,
        "units": art.units,
        "init_candidates": [c.model_dump() for c in art.init_candidates],
        "init_search": art.init_search,
        "history": art.history,
        "stages_confidence": art.summary.get("stages_confidence") or {},
    }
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
    if conf is not None and np.array_equal(
        np.asarray((doc.get("stages") or {}).get(stage, []), np.float64), current
    ):
        doc["confidence"] = {**conf, "stage": stage}
    doc.update(extra or {})
    write_json_atomic(run.alignment_json, doc)
    return doc
