"""The survey flow under one session-scoped prefect_test_harness: run folder, UI artifacts, cache, retries.

The fast tests stop after the survey stage (the stages after it are tested in their own modules);
the full synthetic pipeline with the stubbed segmenter is the slow test at the bottom.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.prefect_harness import read_artifacts

import bim_align.io.images as images_mod
from bim_align.errors import InputError
from bim_align.pipeline import STAGE_NAMES
from bim_align.run_folder import RunFolder

N_IMAGES = 12


def _photos(folder: Path, n: int = N_IMAGES, corrupt: bool = True) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        img = cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (320, 240))
        cv2.imwrite(str(folder / f"IMG_{i:04d}.jpg"), img)
    if corrupt:
        good = (folder / "IMG_0000.jpg").read_bytes()
        (folder / "IMG_9999.jpg").write_bytes(good[: len(good) // 2])  # a truncated upload
        (folder / "notes.txt").write_text("pilot notes")
    return folder


def _bim(path: Path) -> Path:
    path.write_text("v 0 0 0\nv 1000 0 0\nv 0 1000 0\nv 0 0 1000\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    return path


class _Counting:
    """Wraps scan_survey: counts calls, optionally fails the first ``fail_first`` with ``exc``."""

    def __init__(self, real, exc: BaseException | None = None, fail_first: int = 0, delay_s: float = 0.0):
        self.real, self.exc, self.fail_first, self.calls, self.delay_s = real, exc, fail_first, 0, delay_s

    def __call__(self, *a, **k):
        self.calls += 1
        time.sleep(self.delay_s)  # stands in for an expensive stage
        if self.exc is not None and self.calls <= self.fail_first:
            raise self.exc
        return self.real(*a, **k)


@pytest.mark.usefixtures("prefect_harness")
def test_flow_writes_run_folder_artifacts_and_is_cached(tmp_path, monkeypatch) -> None:
    from flows.survey import survey_flow

    photos = _photos(tmp_path / "photos")
    bim = _bim(tmp_path / "bim.obj")
    out = tmp_path / "runs" / "tower-a" / "2026-12-01"
    counter = _Counting(images_mod.scan_survey, delay_s=3.0)
    monkeypatch.setattr(images_mod, "scan_survey", counter)

    r1 = survey_flow(
        images=str(photos), bim=[str(bim)], out=str(out), preset="quick", site="tower-a", stop_after="survey"
    )
    assert counter.calls == 1
    assert r1["stages"]["survey"]["status"] == "ok"
    assert r1["images"] == N_IMAGES
    # the corrupt photo and the text file are reported, not fatal
    assert {s["name"]: s["reason"] for s in r1["skipped"]} == {
        "IMG_9999.jpg": "truncated JPEG (the image data ends before its end-of-image marker)",
        "notes.txt": "not an image file (.txt)",
    }
    log = RunFolder(out).read_log()
    assert log["stages"]["survey"]["status"] == "ok" and log["stages"]["survey"]["wall_s"] >= 0
    assert log["config"]["preset"] == "quick" and log["service"]["artifact_key"] == "tower-a"
    assert sorted(s["name"] for s in log["skipped"]) == ["IMG_9999.jpg", "notes.txt"]
    survey = json.loads((out / "survey.json").read_text())
    assert len(survey["images"]) == N_IMAGES and "IMG_9999.jpg" in {s["name"] for s in survey["skipped"]}
    # results persisted inside the run folder
    assert any((out / ".prefect" / "results").iterdir())
    # UI artifacts keyed by site
    keys = {a.key for a in read_artifacts("tower-a-")}
    assert {"tower-a-report", "tower-a-stages", "tower-a-progress"} <= keys
    report = next(a for a in read_artifacts("tower-a-report") if str(a.flow_run_id) == r1["flow_run_id"])
    assert "IMG_9999.jpg" in report.data and "truncated JPEG" in report.data

    # same inputs: served from cache, the library is not called again
    r2 = survey_flow(
        images=str(photos), bim=[str(bim)], out=str(out), preset="quick", site="tower-a", stop_after="survey"
    )
    assert counter.calls == 1
    assert r2["stages"]["survey"]["state"] == "Cached" and r2["stages"]["survey"]["status"] == "cached"
    assert r2["artifacts"]["survey"] == r1["artifacts"]["survey"]
    assert RunFolder(out).read_log()["stages"]["survey"]["status"] == "cached"
    # the cached stage skipped the (3 s) work
    assert r1["stages"]["survey"]["wall_s"] >= 3.0
    assert r2["stages"]["survey"]["wall_s"] < r1["stages"]["survey"]["wall_s"] - 2.0

    # a changed photo is a new input: computed again
    cv2.imwrite(str(photos / "IMG_0003.jpg"), np.full((240, 320, 3), 77, np.uint8))
    r3 = survey_flow(
        images=str(photos), bim=[str(bim)], out=str(out), preset="quick", site="tower-a", stop_after="survey"
    )
    assert counter.calls == 2 and r3["stages"]["survey"]["status"] == "ok"
    assert r3["artifacts"]["survey"] != r1["artifacts"]["survey"]

    # outputs deleted behind the cache's back: recomputed, not served stale
    (out / "survey.json").unlink()
    r4 = survey_flow(
        images=str(photos), bim=[str(bim)], out=str(out), preset="quick", site="tower-a", stop_after="survey"
    )
    assert counter.calls == 3 and (out / "survey.json").is_file() and r4["stages"]["survey"]["status"] == "ok"


@pytest.mark.usefixtures("prefect_harness")
def test_transient_failure_is_retried(tmp_path, monkeypatch) -> None:
    from flows.survey import survey_flow

    photos = _photos(tmp_path / "photos", corrupt=False)
    counter = _Counting(images_mod.scan_survey, OSError("NFS server not responding"), fail_first=1)
    monkeypatch.setattr(images_mod, "scan_survey", counter)
    r = survey_flow(
        images=str(photos),
        bim=[str(_bim(tmp_path / "b.obj"))],
        out=str(tmp_path / "run"),
        preset="quick",
        stop_after="survey",
    )
    assert counter.calls == 2
    assert r["stages"]["survey"]["status"] == "ok" and r["images"] == N_IMAGES


@pytest.mark.usefixtures("prefect_harness")
def test_deterministic_failure_is_not_retried(tmp_path, monkeypatch) -> None:
    from flows.survey import survey_flow

    photos = _photos(tmp_path / "photos", corrupt=False)
    counter = _Counting(images_mod.scan_survey, InputError("survey photos are all black"), fail_first=5)
    monkeypatch.setattr(images_mod, "scan_survey", counter)
    with pytest.raises(InputError, match="all black"):
        survey_flow(
            images=str(photos),
            bim=[str(_bim(tmp_path / "b.obj"))],
            out=str(tmp_path / "run"),
            preset="quick",
            stop_after="survey",
        )
    assert counter.calls == 1
    st = RunFolder(tmp_path / "run").read_log()["stages"]["survey"]
    assert st["status"] == "failed" and "all black" in st["error"]


@pytest.mark.usefixtures("prefect_harness")
def test_bad_inputs_fail_before_any_stage(tmp_path) -> None:
    from flows.survey import survey_flow

    photos = _photos(tmp_path / "photos", corrupt=False)
    with pytest.raises(InputError, match="BIM file .* does not exist"):
        survey_flow(images=str(photos), bim=[str(tmp_path / "missing.ifc")], out=str(tmp_path / "r1"))
    bad = tmp_path / "corr.json"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        survey_flow(
            images=str(photos),
            bim=[str(_bim(tmp_path / "b.obj"))],
            out=str(tmp_path / "r2"),
            correspondences=str(bad),
        )
    assert not (tmp_path / "r2" / "survey.json").exists()


@pytest.mark.usefixtures("prefect_harness")
def test_mcap_survey(tmp_path) -> None:
    from test_mcap import N_FRAMES, _write_foxglove

    from flows.survey import survey_flow

    log = tmp_path / "flight.mcap"
    _write_foxglove(log)
    out = tmp_path / "run"
    r = survey_flow(
        mcap=str(log),
        bim=[str(_bim(tmp_path / "b.obj"))],
        out=str(out),
        preset="quick",
        stop_after="survey",
        mcap_options={"min_interval_s": 1.5},
    )
    assert r["images"] == (N_FRAMES + 1) // 2
    survey = json.loads((out / "survey.json").read_text())
    assert survey["source"] == "mcap" and len(survey["gps"]) == 2 * N_FRAMES
    # (hidden: the folder's ownership manifest)
    assert sorted(p.name for p in (out / "images").iterdir() if not p.name.startswith(".")) == [
        f"{i:05d}.jpg" for i in range(r["images"])
    ]


def count_with_progress(n: int, progress=None) -> int:
    """Runs in the isolated child process: reports n progress steps."""
    for i in range(1, n + 1):
        progress(i, n, {"loss": 1.0 / i})
    return n * 10


def write_pid_and_sleep(path: str) -> None:
    """Runs in the isolated child process: says who it is, then hangs like a stuck native stage."""
    Path(path).write_text(str(os.getpid()))
    time.sleep(300)


def test_isolated_stage_dies_with_its_worker(tmp_path) -> None:
    """A worker killed outright (OOM, SIGKILL) must not leave its stage process running."""
    pid_file = tmp_path / "child.pid"
    code = (
        "import sys; sys.path.insert(0, sys.argv[2]); from tasks.runtime import run_isolated; "
        "run_isolated('test_flow_survey:write_pid_and_sleep', sys.argv[1])"
    )
    worker = subprocess.Popen(
        [sys.executable, "-c", code, str(pid_file), str(Path(__file__).parent)],
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        assert _wait_for(lambda: pid_file.is_file() and pid_file.read_text(), 120)
        child = int(pid_file.read_text())
        worker.kill()
        worker.wait(30)
        assert _wait_for(lambda: not _alive(child), 30), "stage process outlived its worker"
    finally:
        worker.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (exited, not yet reaped by init) counts as gone
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().split(")")[-1].split()[0] == "Z")


def _wait_for(pred, timeout: float) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return True
        time.sleep(0.2)
    return bool(pred())


def test_isolated_stage_timeout_really_stops_it(tmp_path) -> None:
    from bim_align.errors import StageError
    from tasks.runtime import StageTimeoutError, WorkerLostError, is_transient, run_isolated

    t0 = time.perf_counter()
    with pytest.raises(StageTimeoutError, match="limit"):
        run_isolated("time:sleep", 120, timeout_s=3)
    assert time.perf_counter() - t0 < 30
    with pytest.raises(WorkerLostError, match="exit code 7"):
        run_isolated("os:_exit", 7, timeout_s=60)
    with pytest.raises(InputError, match="does not exist"):
        run_isolated("bim_align.sites:load_registry", str(tmp_path / "nope.yaml"), timeout_s=60)
    assert run_isolated("bim_align.sites:slug", "Tower A / North", timeout_s=60) == "tower-a-north"
    # progress calls made in the child reach the parent's callable, in order
    seen: list = []
    assert (
        run_isolated(
            "test_flow_survey:count_with_progress",
            5,
            timeout_s=120,
            progress=lambda s, t, info: seen.append((s, t, info["loss"])),
        )
        == 50
    )
    assert seen == [(i, 5, pytest.approx(1.0 / i)) for i in range(1, 6)]
    # the retry rule
    assert is_transient(OSError("io")) and is_transient(WorkerLostError("gone"))
    assert not is_transient(InputError("bad")) and not is_transient(StageError("no"))
    assert not is_transient(StageTimeoutError("slow")) and not is_transient(ZeroDivisionError())


def test_cache_key_follows_content_not_location(tmp_path) -> None:
    from bim_align.io.images import scan_survey
    from tasks.runtime import fingerprint

    a = _photos(tmp_path / "a", corrupt=False)
    b = tmp_path / "b"
    shutil.copytree(a, b)
    # same photos, two run folders: same artifact fingerprint (the run folder's location is not content)
    sa, sb = scan_survey(a, tmp_path / "ra"), scan_survey(a, tmp_path / "rb")
    assert fingerprint(a) == fingerprint(b) and fingerprint(sa) == fingerprint(sb)
    cv2.imwrite(str(b / "IMG_0001.jpg"), np.zeros((240, 320, 3), np.uint8))
    assert fingerprint(a) != fingerprint(b)
    assert fingerprint(RunFolder(tmp_path / "ra")) != fingerprint(RunFolder(tmp_path / "rb"))


TINY_SYNTH = {"synth": {"n_images": 6, "width": 160, "height": 120}}


@pytest.mark.usefixtures("prefect_harness")
def test_demo_on_tiny_synthetic_survey_is_cached(tmp_path) -> None:
    """The demo flow on a 6-photo synthetic survey with the stubbed (ground-truth label) segmenter, up to
    the survey stage: synthetic data, BIM units from site.json, correspondences; then all from cache."""
    from flows.survey import demo_flow

    out = tmp_path / "demo"
    r1 = demo_flow(
        out=str(out), preset="quick", seed=0, device="cpu", overrides=TINY_SYNTH, stop_after="survey"
    )
    data = Path(r1["survey_data"])
    site = json.loads((data / "site.json").read_text())
    assert r1["images"] == 6 and r1["stages"]["survey"]["status"] == "ok"
    log = RunFolder(r1["run_dir"]).read_log()
    assert log["config"]["bim"]["units"] == site["units"] and log["config"]["synth"]["n_images"] == 6
    assert log["inputs"]["correspondences"] == str(data / "correspondences.json")
    assert log["service"]["artifact_key"] == r1["site"] == "demo-quick-0"
    assert {"demo-quick-0-report", "demo-quick-0-stages"} <= {a.key for a in read_artifacts("demo-quick-0-")}
    mtime = (data / "site.json").stat().st_mtime_ns
    r2 = demo_flow(
        out=str(out), preset="quick", seed=0, device="cpu", overrides=TINY_SYNTH, stop_after="survey"
    )
    assert r2["stages"]["survey"]["status"] == "cached" and r2["artifacts"] == r1["artifacts"]
    assert (data / "site.json").stat().st_mtime_ns == mtime  # the survey was not generated again


@pytest.mark.slow
@pytest.mark.usefixtures("prefect_harness")
def test_demo_full_pipeline(tmp_path) -> None:
    """The whole pipeline on the quick synthetic survey with the stubbed M0 segmenter (minutes)."""
    from flows.survey import demo_flow

    r = demo_flow(out=str(tmp_path / "demo"), preset="quick", seed=0, device="cpu")
    run = Path(r["run_dir"])
    assert (run / "run.json").is_file() and (run / "survey.json").is_file()
    assert all(s["status"] == "ok" for s in r["stages"].values()), r["stages"]
    # every stage runs but those the config or the inputs leave out, each named with its reason
    assert set(r["not_run"]) <= {"icp"} and set(r["stages"]) == set(STAGE_NAMES) - set(r["not_run"]), r[
        "not_run"
    ]
    assert (run / "alignment.json").is_file() and (run / "aligned_bim.ply").is_file()
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["stages"]["fine"]["rmse_px"]["mean"] < metrics["stages"]["init"]["rmse_px"]["mean"]
    r2 = demo_flow(out=str(tmp_path / "demo"), preset="quick", seed=0, device="cpu")
    assert all(s["status"] == "cached" for s in r2["stages"].values()), r2["stages"]
