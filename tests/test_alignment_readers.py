"""alignment.json has one reader: ``align/alignment_file`` (``read_alignment`` and its typed view ``load_alignment``).

The run summary, the site summary, ``RunFolder.finish`` and the report read through it, so a damaged
file means the same (nothing usable) to all of them.
"""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from bim_align.align.alignment_file import AlignmentDoc, load_alignment, read_alignment
from bim_align.hashing import sha256_file
from bim_align.run_folder import NEEDS_REVIEW, OK, RunFolder
from bim_align.run_summary import final_confidence, summary_lines

ROOT = Path(__file__).resolve().parents[1]
T = [[2.0, 0, 0, 1.0], [0, 2.0, 0, 2.0], [0, 0, 2.0, 3.0], [0, 0, 0, 1.0]]


def _write(root: Path, doc: object) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    p = root / "alignment.json"
    p.write_text(json.dumps(doc))
    return p


def test_typed_view_of_a_written_document(tmp_path):
    _write(
        tmp_path,
        {
            "bim_to_sfm": T,
            "stages": {"init": T, "coarse": [[1, 2]]},
            "scale": 2.0,
            "units": {"bim": "mm"},
            "init_candidates": [{"rotation_index": 3, "score": 1.5}, "junk"],
            "confidence": {"level": "low", "score": 0.4, "reasons": ["r"]},
        },
    )
    doc = load_alignment(tmp_path)
    assert isinstance(doc, AlignmentDoc)
    np.testing.assert_array_equal(doc.bim_to_sfm, np.asarray(T))
    assert list(doc.stages) == ["init"]  # the malformed coarse matrix is left out of the matrices ...
    assert list(doc.stage_entries) == ["init", "coarse"]  # ... but still listed as written
    assert doc.scale == 2.0 and doc.units == {"bim": "mm"}
    assert doc.init_candidates == [{"rotation_index": 3, "score": 1.5}]
    assert doc.confidence["level"] == "low" and doc.history == {} and doc.init_search == {}


@pytest.mark.parametrize("content", [b"{not json", b"\xff\xfe\x00garbage", b"[1, 2]"])
def test_damaged_files_read_as_missing(tmp_path, content):
    (tmp_path / "alignment.json").write_bytes(content)
    assert read_alignment(tmp_path) is None and load_alignment(tmp_path) is None
    assert load_alignment(tmp_path / "nowhere") is None


def test_wrongly_typed_fields_read_as_empty(tmp_path):
    _write(
        tmp_path, {"bim_to_sfm": "x", "stages": [1], "scale": True, "units": 3, "init_candidates": {"a": 1}}
    )
    doc = load_alignment(tmp_path)
    assert doc.bim_to_sfm is None and doc.stages == {} and doc.stage_entries == {}
    assert doc.scale is None and doc.units == {} and doc.init_candidates == [] and doc.confidence is None


def test_run_summary_reads_the_confidence_through_alignment_file(tmp_path):
    (tmp_path / "run.json").write_text(json.dumps({"status": "needs_review", "stages": {}}))
    _write(tmp_path, {"bim_to_sfm": T, "confidence": {"level": "low", "score": 0.52, "reasons": ["a", "b"]}})
    assert "confidence:  low (score 0.52): a (+1 more)" in summary_lines(tmp_path)
    (tmp_path / "alignment.json").write_bytes(b"\xff\xfe")  # damaged: no confidence line, no crash
    assert not any(line.startswith("confidence") for line in summary_lines(tmp_path))
    assert final_confidence({"confidence": "high"}) is None


def test_finish_marks_a_low_confidence_run_for_review(tmp_path):
    for level, damaged, expected in (("low", False, NEEDS_REVIEW), ("high", False, OK), ("low", True, OK)):
        run = RunFolder(tmp_path / f"{level}{damaged}")
        p = _write(run.root, {"bim_to_sfm": T, "confidence": {"level": level}})
        if damaged:
            p.write_bytes(b"\xff\xfe")
        rid = "r1"  # this run wrote the file (confirmed bytes), so finish reads it
        run.write_log(
            {
                "run_id": rid,
                "files": {
                    "alignment.json": {"seen": rid, "bytes": p.stat().st_size, "sha256": sha256_file(p)}
                },
            }
        )
        assert run.finish(OK) == expected, (level, damaged)


def test_no_other_module_parses_alignment_json():
    """Outside alignment_file, library code names alignment.json only to point at it, never to json-load it."""
    offenders = []
    for p in sorted((ROOT / "bim_align").rglob("*.py")):
        if p.name == "alignment_file.py":
            continue
        tree = ast.parse(p.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", None) in ("loads", "load")
                and "alignment" in ast.unparse(node).lower()
            ):
                offenders.append(f"{p.relative_to(ROOT)}:{node.lineno}")
            if (
                isinstance(node, ast.Call)
                and getattr(node.func, "id", getattr(node.func, "attr", None))
                in ("_read_json", "_read", "read_marker")
                and "alignment" in ast.unparse(node).lower()
            ):
                offenders.append(f"{p.relative_to(ROOT)}:{node.lineno}")
    assert offenders == []
