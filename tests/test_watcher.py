"""The upload watcher and the triggers: slow copies start exactly one run after completion, refusals,
two surveys at once, the nightly sweep, and the deployments' schedule and event trigger."""

from __future__ import annotations

import os
import queue
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from helpers.prefect_harness import flow_runs, read_artifacts
from helpers.threads import CheckedThread

from bim_align.sites import is_processed, load_registry

N = 6


def _photos(folder: Path, n: int = N, seed: int = 0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(n):
        cv2.imwrite(
            str(folder / f"IMG_{i:04d}.jpg"),
            cv2.resize(rng.integers(0, 255, (24, 32, 3), np.uint8), (64, 48)),
        )
    return folder


def _registry(tmp: Path, quiet_s: float = 3600.0) -> Path:
    (tmp / "bim.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    f = tmp / "sites.yaml"
    f.write_text(f"""
runs_root: runs
quiet_s: {quiet_s}
sites:
  tower-a:
    bim: bim.obj
    survey_root: uploads/tower-a
    preset: quick
    stop_after: survey
  depot:
    bim: bim.obj
    survey_root: uploads/depot
    preset: quick
    stop_after: survey
""")
    return f


def _copy_slowly(src: Path, dst: Path, delay: float, marker: bool = True) -> float:
    """Copy file by file like an upload; returns the time the upload completed."""
    dst.mkdir(parents=True)
    for p in sorted(src.iterdir()):
        # upload tools write a hidden partial file and rename it when done
        part = dst / f".{p.name}.part"
        shutil.copyfile(p, part)
        os.replace(part, dst / p.name)
        time.sleep(delay)
    if marker:
        (dst / ".complete").touch()
    return time.time()


def _wait(pred, timeout: float = 30.0) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return True
        time.sleep(0.1)
    return pred()


@pytest.mark.usefixtures("prefect_harness")
def test_slow_upload_starts_exactly_one_run_after_completion(tmp_path) -> None:
    from flows.site import site_survey_flow
    from flows.watch import UploadWatcher

    sites = _registry(tmp_path)
    reg = load_registry(sites)
    src = _photos(tmp_path / "card")
    outside = tmp_path / "private.jpg"
    shutil.copyfile(src / "IMG_0000.jpg", outside)
    events: queue.Queue = queue.Queue()
    seen_at: list[float] = []

    def on_complete(site, state):
        seen_at.append(time.time())
        events.put((site, state))

    survey = reg.site("tower-a").survey_root / "2026-12-13"
    with UploadWatcher(reg, on_complete=on_complete, poll_s=0.1):
        done_copying = {}

        def upload():
            _copy_slowly(src, survey, delay=0.3, marker=False)
            os.symlink(outside, survey / "sneaky.jpg")  # refused: would read a file outside the root
            (survey / "flight-plan.kml").write_text("<kml/>")  # refused: not an image or MCAP file
            time.sleep(0.3)
            assert events.empty()  # not complete yet (quiet time is an hour)
            (survey / ".complete").touch()
            done_copying["t"] = time.time()

        t = CheckedThread(target=upload)  # its asserts fail the test
        t.start()
        t.join()
        assert _wait(lambda: not events.empty(), 20)
        time.sleep(1.0)  # more polls: must not fire again
        assert events.qsize() == 1
        assert seen_at[0] >= done_copying["t"] - 0.05  # only after the marker landed
        site, state = events.get()
        assert site == "tower-a" and state.name == "2026-12-13" and len(state.accepted) == N
        assert set(state.refused) == {"sneaky.jpg", "flight-plan.kml"}
        # the handler starts the flow run (the deployment trigger would do the same with these parameters)
        result = site_survey_flow(site=site, survey=state.name, sites_file=str(sites))
    assert result["status"] == "processed" and result["result"]["images"] == N
    run_dir = reg.run_dir("tower-a", "2026-12-13")
    assert sorted(p.name for p in (run_dir / "upload").iterdir()) == sorted(p.name for p in src.iterdir())
    assert is_processed(run_dir)
    runs = [r for r in flow_runs("bim-align-site-survey") if r.parameters.get("survey") == "2026-12-13"]
    assert len(runs) == 1
    # a second trigger for the same survey does not process it again
    again = site_survey_flow(site="tower-a", survey="2026-12-13", sites_file=str(sites))
    assert again["status"] == "already processed"
    assert sum(1 for r in flow_runs("bim-align-survey") if r.parameters.get("out") == str(run_dir)) == 1
    # site history artifacts
    assert {"tower-a-summary", "tower-a-surveys", "tower-a-report"} <= {
        a.key for a in read_artifacts("tower-a-")
    }
    assert (reg.site_dir("tower-a") / "summary.md").read_text().count("| 2026-12-13 | processed |") == 1


def test_watcher_refusals(tmp_path) -> None:
    from flows.watch import UploadWatcher

    reg = load_registry(_registry(tmp_path))
    root = reg.site("depot").survey_root
    root.mkdir(parents=True)
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"\x89PNG")
    fired: list = []
    w = UploadWatcher(reg, on_complete=lambda s, st: fired.append(st), poll_s=0.1)
    with w:
        d = root / "s1"
        d.mkdir()
        _photos(d, 3)
        os.symlink(secret, d / "link.png")
        (d / "script.py").write_text("print('hi')")
        os.symlink(tmp_path, root / "s2")  # a symlinked survey folder
        # a '..' path reported by a (buggy or hostile) event source
        w._touch("depot", root, root / "s1" / ".." / ".." / ".." / "secret.png")
        (d / ".complete").touch()
        assert _wait(lambda: len(fired) == 1, 20)
        time.sleep(0.5)
    refused = {Path(k).name: v for k, v in w.refused.items()}
    assert "symlink" in refused["link.png"]
    assert "not an image or MCAP" in refused["script.py"]
    assert "survey folder refused: symlink" in refused["s2"]
    assert any("'..'" in v or "escapes" in v for k, v in w.refused.items() if ".." in k)
    assert len(fired) == 1 and fired[0].name == "s1"
    assert fired[0].accepted == [f"IMG_{i:04d}.jpg" for i in range(3)]
    assert secret.read_bytes() == b"\x89PNG" and (d / "link.png").is_symlink()  # nothing touched


def test_quiet_time_completion_without_marker(tmp_path) -> None:
    from flows.watch import UploadWatcher

    reg = load_registry(_registry(tmp_path, quiet_s=1.5))
    fired: list = []
    root = reg.site("depot").survey_root
    with UploadWatcher(reg, on_complete=lambda s, st: fired.append(time.time()), poll_s=0.1):
        last = _copy_slowly(_photos(tmp_path / "card", 4), root / "s1", delay=0.2, marker=False)
        assert _wait(lambda: len(fired) == 1, 20)
        time.sleep(0.5)
    assert len(fired) == 1 and fired[0] - last >= 1.0


@pytest.mark.usefixtures("prefect_harness")
def test_two_surveys_at_once_each_processed_once(tmp_path) -> None:
    from flows.site import nightly_flow, site_survey_flow
    from flows.watch import UploadWatcher

    sites = _registry(tmp_path)
    reg = load_registry(sites)
    events: queue.Queue = queue.Queue()
    with UploadWatcher(reg, on_complete=lambda s, st: events.put((s, st.name)), poll_s=0.1):
        ups = [
            CheckedThread(
                target=_copy_slowly,
                args=(
                    _photos(tmp_path / f"card{i}", 4, seed=i),
                    reg.site(site).survey_root / "2026-12-14",
                    0.15,
                ),
            )
            for i, site in enumerate(("tower-a", "depot"))
        ]
        for t in ups:
            t.start()
        for t in ups:
            t.join()
        assert _wait(lambda: events.qsize() >= 2, 20)
        time.sleep(1.0)
    got = sorted(events.get() for _ in range(events.qsize()))
    assert got == [("depot", "2026-12-14"), ("tower-a", "2026-12-14")]
    results = [site_survey_flow(site=s, survey=n, sites_file=str(sites)) for s, n in got]
    assert [r["status"] for r in results] == ["processed", "processed"]
    # the nightly sweep finds nothing left to do
    assert nightly_flow(sites_file=str(sites)) == []
    for s, n in got:
        out = str(reg.run_dir(s, n))
        assert sum(1 for r in flow_runs("bim-align-survey") if r.parameters.get("out") == out) == 1


@pytest.mark.usefixtures("prefect_harness")
def test_nightly_processes_complete_unprocessed_surveys(tmp_path) -> None:
    from flows.site import nightly_flow

    sites = _registry(tmp_path, quiet_s=3600.0)
    reg = load_registry(sites)
    _photos(reg.site("depot").survey_root / "old", 3)
    (reg.site("depot").survey_root / "old" / ".complete").touch()
    _photos(reg.site("depot").survey_root / "uploading", 3)  # recent files, no marker: not complete
    bad = reg.site("tower-a").survey_root / "too-few"
    _photos(bad, 2)  # fewer photos than a survey needs: an InputError, retrying cannot help
    (bad / ".complete").touch()
    out = nightly_flow(sites_file=str(sites))
    assert [(r["site"], r["survey"], r["status"]) for r in out] == [
        ("depot", "old", "processed"),
        ("tower-a", "too-few", "failed"),
    ]
    assert "at least 3 are needed" in out[1]["error"]
    # nothing left: the bad upload is not retried every night while it stays the same
    assert nightly_flow(sites_file=str(sites)) == []
    assert not reg.run_dir("depot", "uploading").exists()
    # the user adds the missing photo: retried, and processed
    shutil.copyfile(tmp_path / "uploads" / "depot" / "old" / "IMG_0000.jpg", bad / "IMG_0002.jpg")
    out = nightly_flow(sites_file=str(sites))
    assert [(r["site"], r["survey"], r["status"]) for r in out] == [("tower-a", "too-few", "processed")]


@pytest.mark.usefixtures("prefect_harness")
def test_deployments_schedule_and_upload_trigger(tmp_path) -> None:
    import jinja2

    from bim_align.sites import survey_state
    from flows.serve import build_deployments
    from flows.watch import SURVEY_EVENT, emit_survey_complete

    reg = load_registry(_registry(tmp_path))
    nightly, upload = build_deployments(reg)
    assert nightly.name == "nightly" and nightly.parameters == {"sites_file": str(reg.path)}
    assert [s.schedule.cron for s in nightly.schedules] == ["0 2 * * *"]
    assert upload.name == "on-upload" and not upload.schedules
    (trig,) = upload.triggers
    assert trig.expect == {SURVEY_EVENT} and trig.posture == "Reactive" and trig.threshold == 1
    assert trig.match.root["prefect.resource.id"] == "bim-align.survey.*"
    # the event the watcher emits fills the trigger's parameter templates with the right survey
    d = reg.site("depot").survey_root / "s9"
    _photos(d, 3)
    event = emit_survey_complete("depot", survey_state(d, reg.site("depot").survey_root, 0.0))
    assert event is not None and event.event == SURVEY_EVENT
    assert event.resource.id == "bim-align.survey.depot.s9"
    params = {k: jinja2.Template(v).render(event=event) for k, v in trig.parameters.items()}
    assert params == {"site": "depot", "survey": "s9"}


def test_prefect_yaml_matches_served_deployments() -> None:
    import yaml

    from bim_align.sites import SiteRegistry
    from flows.serve import survey_trigger

    spec = yaml.safe_load((Path(__file__).resolve().parents[1] / "deployments" / "prefect.yaml").read_text())
    deps = {d["name"]: d for d in spec["deployments"]}
    assert deps["nightly"]["entrypoint"] == "flows/site.py:nightly_flow"
    assert deps["nightly"]["schedules"][0]["cron"] == SiteRegistry().nightly_cron
    assert deps["on-upload"]["entrypoint"] == "flows/site.py:site_survey_flow"
    served = survey_trigger().model_dump(mode="json")
    (declared,) = deps["on-upload"]["triggers"]
    for field in ("type", "match", "expect", "for_each", "posture", "threshold", "parameters", "name"):
        got = declared[field]
        assert (sorted(got) if isinstance(got, list) else got) == (
            sorted(served[field]) if isinstance(served[field], list) else served[field]
        ), field
    for d in deps.values():  # every entrypoint exists
        module, fn = d["entrypoint"].split(":")
        import importlib

        assert hasattr(importlib.import_module(module.removesuffix(".py").replace("/", ".")), fn)


def test_serve_refuses_without_a_server(tmp_path, monkeypatch) -> None:
    import types

    import prefect.settings

    from bim_align.errors import InputError
    from flows.serve import serve

    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    monkeypatch.setattr(
        prefect.settings,
        "get_current_settings",
        lambda: types.SimpleNamespace(api=types.SimpleNamespace(url=None)),
    )
    with pytest.raises(InputError, match="prefect server start --host 127.0.0.1"):
        serve(_registry(tmp_path), watch=False)
