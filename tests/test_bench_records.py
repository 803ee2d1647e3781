"""``benchmarks/accuracy.py --reuse`` on a work folder moved since it was prepared: its stage records
(``.bench/*.json``, absolute paths) are read with their paths moved to the folder's new place."""

from __future__ import annotations

import json
from pathlib import Path

from helpers.benchmarks import load_benchmark

from bim_align.artifacts import SurveyArtifact


def _record(work: Path) -> dict:
    art = SurveyArtifact(run_dir=str(work / "base"), image_dir=str(work / "survey" / "images"))
    return {"type": "SurveyArtifact", "artifact": art.model_dump(mode="json")}


def test_a_moved_work_folder_reuses_its_records_at_the_new_place(tmp_path: Path) -> None:
    bench = load_benchmark("accuracy")
    old, new = tmp_path / "old" / "zoo1001", tmp_path / "elsewhere" / "zoo1001"
    saved = tmp_path / "survey.json"
    saved.write_text(json.dumps(_record(old)))
    rec = bench.read_bench_record(saved, new)
    art = SurveyArtifact.model_validate(rec["artifact"])
    assert art.run_dir == str(new / "base")
    assert art.image_dir == str(new / "survey" / "images")
    # In place, or a sibling whose name starts with the old one's: nothing is rewritten.
    assert bench.read_bench_record(saved, old) == json.loads(saved.read_text())
    sibling = tmp_path / "old" / "zoo10010"
    saved.write_text(json.dumps(_record(sibling)))
    moved = bench.read_bench_record(saved, new)
    assert moved["artifact"]["run_dir"] == str(new / "base")
    assert str(sibling) not in json.dumps(moved)
