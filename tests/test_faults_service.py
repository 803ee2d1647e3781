"""Service faults (issue 15 rows 5, 6, 9, 11): uploads complete and processed exactly once per version,
``upload/`` rebuilt on every claim, atomic stale-claim takeover with a heartbeat, deterministic
failures not retried every night."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from bim_align.errors import InputError
from bim_align.sites import (
    CLAIM_MARKER,
    ClaimLostError,
    UploadChangedError,
    claim,
    claim_is_stale,
    load_registry,
    mark_failed,
    mark_processed,
    pending_surveys,
    plan_survey,
    stage_upload,
    summarize_site,
    summary_markdown,
    survey_state,
    upload_fingerprint,
)

WEEK_S = 7 * 24 * 3600.0


def _photos(folder: Path, n: int, seed: int = 0, start: int = 0) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for i in range(start, start + n):
        cv2.imwrite(
            str(folder / f"IMG_{i:04d}.jpg"),
            cv2.resize(rng.integers(0, 255, (24, 32, 3), np.uint8), (64, 48)),
        )
    return folder


def _registry(tmp: Path, quiet_s: float | None = None, extra: str = "") -> Path:
    (tmp / "bim.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    f = tmp / "sites.yaml"
    quiet = f"quiet_s: {quiet_s}\n" if quiet_s is not None else ""
    f.write_text(f"""runs_root: runs
{quiet}{extra}sites:
  tower-a:
    bim: bim.obj
    survey_root: uploads/tower-a
    preset: quick
    stop_after: survey
""")
    return f


def _upload(src: Path, dst: Path, names: list[str], camera_time: float | None = None) -> None:
    """Copy like an upload tool: a hidden partial file renamed into place; ``camera_time`` keeps the
    source's old mtime (``cp -p``, ``rsync -t``)."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in names:
        part = dst / f".{name}.part"
        shutil.copyfile(src / name, part)
        if camera_time is not None:
            os.utime(part, (camera_time, camera_time))
        os.replace(part, dst / name)


def _age(folder: Path, seconds: float) -> None:
    """Make everything in ``folder`` (and the folder) look ``seconds`` old."""
    t = time.time() - seconds
    for p in [*folder.iterdir(), folder]:
        os.utime(p, (t, t), follow_symlinks=False)


# --- row 5: a stalled copy without a marker ---------------------------------------------------------


def test_stalled_copy_without_marker_is_not_a_complete_survey(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path))  # the default quiet time
    assert reg.quiet_s == 300.0
    card = _photos(tmp_path / "card", 8)
    names = sorted(p.name for p in card.iterdir())
    survey = reg.site("tower-a").survey_root / "2026-12-13"
    # 5 of 8 photos copied with the camera's mtimes (a week old), then the copy stalls 3 s
    _upload(card, survey, names[:5], camera_time=time.time() - WEEK_S)
    st = survey_state(survey, survey.parent, reg.quiet_s, now=time.time() + 3)
    assert not st.complete and st.completeness is None and "quiet time 300" in st.reason
    assert pending_surveys(reg, now=time.time() + 3) == []
    # the old file mtimes alone would have passed a 60 s quiet time; the folder's own change does not
    assert not survey_state(survey, survey.parent, 60.0, now=time.time() + 3).complete
    # a hidden partial file still growing holds completion back even when everything else is old
    _age(survey, 3600)
    (survey / f".{names[5]}.part").write_bytes(b"\xff\xd8" + b"\x00" * 100)
    st = survey_state(survey, survey.parent, 60.0)
    assert not st.complete and f".{names[5]}.part" in st.reason and st.accepted == names[:5]


def test_quiet_time_completion_warns_and_a_later_change_is_a_new_version(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path, quiet_s=2.0))
    card = _photos(tmp_path / "card", 8)
    names = sorted(p.name for p in card.iterdir())
    root = reg.site("tower-a").survey_root
    survey = root / "2026-12-13"
    _upload(card, survey, names[:5])
    _age(survey, 10)
    st = survey_state(survey, root, reg.quiet_s)
    assert st.complete and st.completeness == "quiet_time"
    assert "no .complete marker" in st.reason and "processed again as a new version" in st.reason
    plan = plan_survey(reg, "tower-a", st)
    assert (plan.action, plan.version, plan.run_dir) == ("process", 1, reg.run_dir("tower-a", "2026-12-13"))
    held = claim(plan.run_dir, reg.claim_stale_s)
    stage_upload(st, plan.run_dir / "upload")
    mark_processed(plan.run_dir, {"images": 5}, state=st, claim=held)
    v1 = json.loads((plan.run_dir / ".processed").read_text())
    assert v1["completeness"] == "quiet_time" and [f["name"] for f in v1["files"]] == names[:5]
    assert plan_survey(reg, "tower-a", survey_state(survey, root, reg.quiet_s)).action == "processed"
    # the copy resumes: 3 more photos. Not complete until quiet again, then version 2 in its own folder
    _upload(card, survey, names[5:])
    assert not survey_state(survey, root, reg.quiet_s).complete
    _age(survey, 10)
    st2 = survey_state(survey, root, reg.quiet_s)
    assert [s.name for _, s in pending_surveys(reg)] == ["2026-12-13"]
    plan2 = plan_survey(reg, "tower-a", st2)
    assert (plan2.action, plan2.version) == ("process", 2)
    assert plan2.run_dir == reg.runs_root / "tower-a" / "2026-12-13-v2"
    held = claim(
        plan2.run_dir, reg.claim_stale_s, identity={"site": "tower-a", "survey": "2026-12-13", "version": 2}
    )
    stage_upload(st2, plan2.run_dir / "upload")
    mark_processed(plan2.run_dir, {"images": 8}, state=st2, claim=held)
    # version 1 is untouched, and both versions are in the site summary
    assert json.loads((plan.run_dir / ".processed").read_text()) == v1
    assert sorted(p.name for p in (plan.run_dir / "upload").iterdir()) == names[:5]
    assert sorted(p.name for p in (plan2.run_dir / "upload").iterdir()) == names
    assert plan_survey(reg, "tower-a", st2).action == "processed" and pending_surveys(reg) == []
    rows = {r.survey: r for r in summarize_site(reg, "tower-a")}
    assert (rows["2026-12-13"].status, rows["2026-12-13-v2"].status) == ("superseded", "processed")
    assert rows["2026-12-13-v2"].upload == "2026-12-13" and rows["2026-12-13-v2"].version == 2
    assert "Taken as complete by quiet time" in summary_markdown("tower-a", list(rows.values()))


def test_watcher_reports_each_upload_version_once(tmp_path: Path) -> None:
    from flows.watch import UploadWatcher

    reg = load_registry(_registry(tmp_path, quiet_s=1.0))
    root = reg.site("tower-a").survey_root
    survey = _photos(root / "s1", 3)
    (survey / ".complete").touch()
    fired: list[str] = []
    w = UploadWatcher(reg, on_complete=lambda site, st: fired.append(upload_fingerprint(st)))
    for _ in range(2):
        w.scan()
        w.check()
    assert len(fired) == 1
    # a run holds the survey; a photo is added meanwhile: nothing reported while that run lives
    run = reg.run_dir("tower-a", "s1")
    held = claim(run, reg.claim_stale_s)
    first = survey_state(survey, root, 1.0)
    _photos(survey, 1, seed=3, start=3)
    w.scan()
    w.check()
    assert len(fired) == 1
    mark_processed(run, {}, state=first, claim=held)  # the run finishes with the 3-photo upload
    w.check()  # still a candidate: the 4-photo upload is reported, for version 2
    assert len(fired) == 2 and fired[1] == upload_fingerprint(survey_state(survey, root, 1.0)) != fired[0]
    assert w.emitted == [("tower-a", "s1"), ("tower-a", "s1")]
    w.scan()
    w.check()
    assert len(fired) == 2


def test_version_folder_of_another_upload_is_not_taken(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path, quiet_s=1.0))
    root = reg.site("tower-a").survey_root
    # a user's own upload folder happens to be called like version 2 of another survey
    other = _photos(root / "north-v2", 3)
    (other / ".complete").touch()
    held = claim(
        reg.run_dir("tower-a", "north-v2"), identity={"site": "tower-a", "survey": "north-v2", "version": 1}
    )
    mark_processed(reg.run_dir("tower-a", "north-v2"), {}, state=survey_state(other, root, 1.0), claim=held)
    north = _photos(root / "north", 3)
    (north / ".complete").touch()
    held = claim(
        reg.run_dir("tower-a", "north"), identity={"site": "tower-a", "survey": "north", "version": 1}
    )
    mark_processed(reg.run_dir("tower-a", "north"), {}, state=survey_state(north, root, 1.0), claim=held)
    _photos(north, 1, seed=5, start=3)
    plan = plan_survey(reg, "tower-a", survey_state(north, root, 1.0))
    assert (plan.action, plan.version, plan.run_dir.name) == ("process", 3, "north-v3")


# --- row 6: upload/ rebuilt from scratch on every claim ----------------------------------------------


def test_restaging_drops_deleted_photos_and_takes_replaced_content(tmp_path: Path) -> None:
    root = tmp_path / "uploads"
    survey = _photos(root / "s1", 4)
    run = tmp_path / "runs" / "s1"
    stage_upload(survey_state(survey, root, 0.0), run / "upload")
    old_bytes = (run / "upload" / "IMG_0001.jpg").read_bytes()
    # a retry after the user deleted one photo and replaced another (new file renamed over the old)
    (survey / "IMG_0000.jpg").unlink()
    new = _photos(tmp_path / "card2", 2, seed=7)
    os.replace(new / "IMG_0001.jpg", survey / "IMG_0001.jpg")
    images, mcap = stage_upload(survey_state(survey, root, 0.0), run / "upload")
    assert mcap is None and images == run / "upload"
    assert sorted(p.name for p in images.iterdir()) == ["IMG_0001.jpg", "IMG_0002.jpg", "IMG_0003.jpg"]
    staged = (images / "IMG_0001.jpg").read_bytes()
    assert staged == (survey / "IMG_0001.jpg").read_bytes() and staged != old_bytes
    assert [p.name for p in run.iterdir()] == ["upload"]  # no temporary or old folder left
    # a file that changes between reading the folder and staging it: refused, the staged copy kept
    st = survey_state(survey, root, 0.0)
    with open(survey / "IMG_0002.jpg", "ab") as f:
        f.write(b"more bytes")
    with pytest.raises(UploadChangedError, match="IMG_0002.jpg changed"):
        stage_upload(st, run / "upload")
    assert sorted(p.name for p in (run / "upload").iterdir()) == [
        "IMG_0001.jpg",
        "IMG_0002.jpg",
        "IMG_0003.jpg",
    ]
    assert [p.name for p in run.iterdir()] == ["upload"]


# --- row 11: stale claims taken over by exactly one process; a heartbeat keeps a live one -----------


def _contend(dirs: list[str], barrier, results) -> None:
    for i, d in enumerate(dirs):
        barrier.wait()
        results.put((i, os.getpid(), claim(d, stale_s=60.0) is not None))


def test_eight_way_stale_claim_takeover_has_one_winner_in_20_rounds(tmp_path: Path) -> None:
    rounds, n = 20, 8
    dirs = []
    for i in range(rounds):
        d = tmp_path / f"run{i}"
        d.mkdir()
        (d / CLAIM_MARKER).write_text(json.dumps({"owner": "crashed", "token": "dead", "t": 0}))
        os.utime(d / CLAIM_MARKER, (time.time() - 3600, time.time() - 3600))  # heartbeat an hour old
        dirs.append(str(d))
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_contend, args=(dirs, barrier, results)) for _ in range(n)]
    for p in procs:
        p.start()
    got = [results.get(timeout=120) for _ in range(rounds * n)]
    for p in procs:
        p.join(30)
    winners = [sum(won for i, _, won in got if i == r) for r in range(rounds)]
    assert winners == [1] * rounds
    for r, d in enumerate(dirs):
        owner = json.loads((Path(d) / CLAIM_MARKER).read_text())
        (winner_pid,) = [pid for i, pid, won in got if i == r and won]
        assert owner["pid"] == winner_pid and owner["token"] != "dead"


def _hold_and_die(run_dir: str, every_s: float, started) -> None:
    c = claim(run_dir, stale_s=60.0)
    c.start_heartbeat(every_s)
    started.set()
    time.sleep(1.5)
    os._exit(0)  # killed mid-run: no release, no stop_heartbeat


def test_heartbeat_keeps_a_live_claim_and_stops_with_its_process(tmp_path: Path) -> None:
    run = tmp_path / "run"
    ctx = mp.get_context("spawn")
    started = ctx.Event()
    p = ctx.Process(target=_hold_and_die, args=(str(run), 0.2, started))
    p.start()
    assert started.wait(60)
    marker = run / CLAIM_MARKER
    t0 = marker.stat().st_mtime
    time.sleep(0.8)
    assert marker.stat().st_mtime > t0  # refreshed while the owner lives
    assert claim(run, stale_s=1.0) is None  # older than the stale limit, but alive: not taken over
    p.join(30)
    time.sleep(1.0)  # the heartbeat notices its parent is gone
    beat = marker.stat().st_mtime
    time.sleep(1.5)
    assert marker.stat().st_mtime == beat  # nobody refreshes a dead run's claim
    assert claim_is_stale(run, 1.0) is True and claim(run, stale_s=1.0) is not None


def test_taken_over_run_cannot_mark_processed_or_release_the_new_owner(tmp_path: Path) -> None:
    run = tmp_path / "run"
    first = claim(run, stale_s=10.0)
    assert first is not None and claim(run, stale_s=10.0) is None
    os.utime(run / CLAIM_MARKER, (time.time() - 60, time.time() - 60))  # first's heartbeat stopped
    second = claim(run, stale_s=10.0)
    assert second is not None and second.owned() and not first.owned()
    with pytest.raises(ClaimLostError, match="taken over"):
        mark_processed(run, {}, claim=first)
    run_state = survey_state(_photos(tmp_path / "up" / "s", 3), tmp_path / "up", 0.0)
    with pytest.raises(ClaimLostError):
        mark_failed(run, run_state, "StageError: x", claim=first)
    first.release()
    assert not (run / ".processed").exists() and not (run / ".failed").exists() and second.owned()
    mark_processed(run, {}, claim=second)
    assert (run / ".processed").is_file() and not (run / CLAIM_MARKER).exists()


def test_claim_deadline_and_registry_limits(tmp_path: Path) -> None:
    from flows.site import run_limit_s
    from flows.survey import DEFAULT_TIMEOUTS_S

    # the backstop deadline outlasts every stage at its timeout, retried
    assert run_limit_s() > 3 * sum(DEFAULT_TIMEOUTS_S.values())
    run = tmp_path / "run"
    assert claim(run, stale_s=600.0, deadline_s=0.5) is not None
    assert claim(run, stale_s=600.0) is None
    time.sleep(0.6)
    assert claim_is_stale(run, 600.0) is True  # heartbeat fresh, but the run outlived any possible run
    assert claim(run, stale_s=600.0) is not None
    reg = load_registry(_registry(tmp_path))
    assert reg.claim_stale_s >= 3 * reg.claim_heartbeat_s
    bad = tmp_path / "bad"
    bad.mkdir()
    with pytest.raises(InputError, match="at least 3 x claim_heartbeat_s"):
        load_registry(_registry(bad, extra="claim_heartbeat_s: 60\nclaim_stale_s: 90\n"))
    with pytest.raises(InputError, match="quiet_s"):
        load_registry(_registry(bad, quiet_s=-1))


# --- row 9 (service part): deterministic failures wait for changed inputs ---------------------------


def test_deterministic_failure_waits_for_changed_inputs(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path, quiet_s=1.0))
    site = reg.site("tower-a")
    survey = _photos(site.survey_root / "s1", 3)
    (survey / ".complete").touch()
    st = survey_state(survey, site.survey_root, 1.0)
    run = reg.run_dir("tower-a", "s1")
    held = claim(run)
    mark_failed(run, st, "StageError: COLMAP crashed twice on IMG_0001.jpg", site=site, claim=held)
    assert not (run / CLAIM_MARKER).exists()
    assert plan_survey(reg, "tower-a", st).action == "failed" and pending_surveys(reg) == []
    # a fixed BIM (not the upload) is a reason to try again
    os.utime(site.bim[0], (time.time() + 5, time.time() + 5))
    assert plan_survey(reg, "tower-a", st).action == "process"
    assert [s.name for _, s in pending_surveys(reg)] == ["s1"]


@pytest.mark.usefixtures("prefect_harness")
def test_service_failures_transient_released_deterministic_kept(tmp_path: Path, monkeypatch) -> None:
    import flows.site
    from flows.site import nightly_flow
    from tasks.runtime import DeterministicCrashError

    sites = _registry(tmp_path, quiet_s=1.0, extra="max_attempts: 2\n")
    reg = load_registry(sites)
    root = reg.site("tower-a").survey_root
    for name in ("flaky", "broken"):
        (_photos(root / name, 3) / ".complete").touch()
    calls: list[str] = []

    def pipeline(**kw):
        from bim_align.run_folder import RunFolder

        name = Path(kw["out"]).name
        calls.append(name)
        assert (Path(kw["out"]) / CLAIM_MARKER).is_file()  # held while the pipeline runs
        RunFolder(kw["out"]).start({"seed": 0}, "cpu")  # the run began, then failed
        if name == "broken":  # row 9: COLMAP died twice on the same image
            raise DeterministicCrashError("sfm: killed by SIGSEGV twice on the same input (IMG_0001.jpg)")
        raise OSError("NFS hiccup")

    monkeypatch.setattr(flows.site, "survey_pipeline", pipeline)
    out = nightly_flow(sites_file=str(sites))
    assert sorted((r["survey"], r["status"]) for r in out) == [("broken", "failed"), ("flaky", "failed")]
    broken, flaky = reg.run_dir("tower-a", "broken"), reg.run_dir("tower-a", "flaky")
    assert (broken / ".failed").is_file() and not (broken / CLAIM_MARKER).exists()
    assert not (flaky / ".failed").exists() and not (flaky / CLAIM_MARKER).exists()  # released for a retry
    assert json.loads((flaky / ".attempts").read_text())["count"] == 1
    run_json = json.loads((flaky / "run.json").read_text())
    assert run_json["upload"]["completeness"] == "marker" and run_json["upload"]["files"] == 3
    # next night: only the transient one is retried; its second failure on the same inputs is the last
    calls.clear()
    nightly_flow(sites_file=str(sites))
    assert calls == ["flaky"] and (flaky / ".failed").is_file()
    assert "failed 2 times" in json.loads((flaky / ".failed").read_text())["error"]
    calls.clear()
    assert nightly_flow(sites_file=str(sites)) == [] and calls == []


@pytest.mark.usefixtures("prefect_harness")
def test_flow_processes_a_changed_upload_as_version_2(tmp_path: Path) -> None:
    from flows.site import nightly_flow, site_survey_flow

    sites = _registry(tmp_path, quiet_s=1.0)
    reg = load_registry(sites)
    root = reg.site("tower-a").survey_root
    card = _photos(tmp_path / "card", 5)
    names = sorted(p.name for p in card.iterdir())
    _upload(card, root / "s1", names[:3])
    _age(root / "s1", 5)
    r1 = site_survey_flow(site="tower-a", survey="s1", sites_file=str(sites))
    assert (r1["status"], r1["version"], r1["result"]["images"]) == ("processed", 1, 3)
    assert r1["completeness"] == "quiet_time" and "no .complete marker" in r1["warning"]
    v1 = reg.run_dir("tower-a", "s1")
    assert "no .complete marker" in json.loads((v1 / "run.json").read_text())["upload"]["warning"]
    survey_v1 = (v1 / "survey.json").read_text()
    assert (
        site_survey_flow(site="tower-a", survey="s1", sites_file=str(sites))["status"] == "already processed"
    )
    # the rest of the photos arrive, then the marker
    _upload(card, root / "s1", names[3:])
    (root / "s1" / ".complete").touch()
    out = nightly_flow(sites_file=str(sites))
    assert [(r["survey"], r["status"], r["version"]) for r in out] == [("s1", "processed", 2)]
    assert out[0]["result"]["images"] == 5 and out[0]["run_dir"] == str(reg.runs_root / "tower-a" / "s1-v2")
    assert (v1 / "survey.json").read_text() == survey_v1  # the first version's results stay as they were
    assert nightly_flow(sites_file=str(sites)) == []
