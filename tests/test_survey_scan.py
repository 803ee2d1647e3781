"""Survey scanning: good photos described, bad ones skipped with a reason, too few is an error."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bim_align.errors import InputError
from bim_align.hashing import sha256_file
from bim_align.io.images import scan_survey, write_survey
from bim_align.run_folder import RunFolder, atomic_dir, atomic_file


def _photo(path, seed, w=64, h=48):
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))


def test_scan_lists_good_and_skips_bad(tmp_path):
    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(3):
        _photo(d / f"{i:04d}.jpg", i)
    _photo(d / "0003.png", 3, w=80, h=60)
    good = (d / "0000.jpg").read_bytes()
    (d / "truncated.jpg").write_bytes(good[: len(good) // 2])
    (d / "garbage.jpg").write_bytes(b"not a jpeg at all" * 10)
    (d / "empty.png").write_bytes(b"")
    (d / "notes.txt").write_text("hello")
    art = scan_survey(d, tmp_path / "run")
    names = [r.name for r in art.images]
    assert names == ["0000.jpg", "0001.jpg", "0002.jpg", "0003.png"]
    assert art.images[3].width == 80 and art.images[3].height == 60
    assert art.images[0].sha256 == sha256_file(d / "0000.jpg")
    reasons = {s.name: s.reason for s in art.skipped}
    assert set(reasons) == {"truncated.jpg", "garbage.jpg", "empty.png", "notes.txt"}
    assert "truncated" in reasons["truncated.jpg"]
    assert "empty" in reasons["empty.png"]
    out = write_survey(art, tmp_path / "run" / "survey.json")
    data = json.loads((tmp_path / "run" / "survey.json").read_text())
    assert [s["name"] for s in data["skipped"]] == [s.name for s in art.skipped]
    assert out.files["survey"].path == "survey.json"


def test_too_few_images_names_the_survey(tmp_path):
    d = tmp_path / "site-a-survey-7"
    d.mkdir()
    _photo(d / "a.jpg", 0)
    (d / "b.jpg").write_bytes(b"broken")
    with pytest.raises(InputError, match="site-a-survey-7.*1 usable"):
        scan_survey(d, tmp_path / "run")
    with pytest.raises(InputError, match="does not exist"):
        scan_survey(tmp_path / "nope", tmp_path / "run")


def test_atomic_outputs_survive_a_failed_stage(tmp_path):
    target = tmp_path / "sfm"
    with atomic_dir(target) as d:
        (d / "model.bin").write_text("good")
    with pytest.raises(RuntimeError), atomic_dir(target) as d:
        (d / "model.bin").write_text("half-written")
        raise RuntimeError("mapper crashed")
    assert (target / "model.bin").read_text() == "good"
    assert [p.name for p in tmp_path.iterdir()] == ["sfm"]
    f = tmp_path / "a.json"
    with atomic_file(f) as t:
        t.write_text("1")
    with pytest.raises(ValueError), atomic_file(f) as t:
        t.write_text("2")
        raise ValueError
    assert f.read_text() == "1"


def test_run_json_records_stages(tmp_path):
    from bim_align.config import preset

    run = RunFolder(tmp_path / "r")
    run.start(preset("quick"), device="cpu")
    with run.stage("sfm") as info:
        info["registered"] = 5
    with pytest.raises(KeyError), run.stage("dense"):
        raise KeyError("x")
    log = run.read_log()
    assert log["config"]["preset"] == "quick" and log["seed"] == 0 and log["device"] == "cpu"
    assert log["stages"]["sfm"]["status"] == "ok" and log["stages"]["sfm"]["registered"] == 5
    assert log["stages"]["dense"]["status"] == "failed" and "KeyError" in log["stages"]["dense"]["error"]
    assert "torch" in log["versions"]
    run.start(preset("quick"), device="cpu")  # a re-run starts afresh; the last run's records are kept aside
    log = run.read_log()
    assert log["stages"] == {} and log["status"] == "running"
    assert log["previous_runs"][-1]["stages"] == {"sfm": "ok", "dense": "failed"}
