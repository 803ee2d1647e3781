"""The site registry: loading, completeness, refusals, staging uploads, claims, summaries (pure, no Prefect)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from bim_align.errors import InputError
from bim_align.sites import (
    claim,
    classify_upload,
    is_processed,
    list_surveys,
    load_registry,
    mark_processed,
    pending_surveys,
    release,
    safe_name,
    slug,
    stage_upload,
    summarize_site,
    summary_markdown,
    survey_state,
    write_site_summary,
)

JPEG = bytes.fromhex("ffd8ffe000104a464946") + b"\x00" * 20 + b"\xff\xd9"


def _registry(tmp: Path, quiet_s: float = 60.0) -> Path:
    (tmp / "models").mkdir()
    (tmp / "models" / "a.obj").write_text("v 0 0 0\n")
    f = tmp / "sites.yaml"
    f.write_text(f"""
runs_root: runs
quiet_s: {quiet_s}
nightly_cron: "30 1 * * *"
sites:
  tower-a:
    bim: models/a.obj
    survey_root: uploads/tower-a
    preset: quick
    bim_units: mm
  depot:
    bim: [models/a.obj]
    survey_root: uploads/depot
""")
    return f


def test_registry_resolves_paths_and_validates(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path))
    assert sorted(reg.sites) == ["depot", "tower-a"]
    a = reg.site("tower-a")
    assert a.bim == [tmp_path / "models" / "a.obj"] and a.survey_root == tmp_path / "uploads" / "tower-a"
    assert a.preset == "quick" and a.bim_units == "mm" and reg.nightly_cron == "30 1 * * *"
    assert reg.run_dir("depot", "2026-12-01") == tmp_path / "runs" / "depot" / "2026-12-01"
    with pytest.raises(InputError, match="not in the registry"):
        reg.site("nowhere")
    with pytest.raises(InputError, match="not a plain folder name"):
        reg.run_dir("depot", "../../etc")
    bad = tmp_path / "bad.yaml"
    bad.write_text("sites:\n  Tower A:\n    bim: x\n    survey_root: y\n")
    with pytest.raises(InputError, match="lowercase"):
        load_registry(bad)
    with pytest.raises(InputError, match="does not exist"):
        load_registry(tmp_path / "none.yaml")
    assert slug("Tower A / North wing") == "tower-a-north-wing" and safe_name("s1", "survey") == "s1"


def test_upload_refusals(tmp_path: Path) -> None:
    root = tmp_path / "up"
    (root / "s1").mkdir(parents=True)
    outside = tmp_path / "secret.jpg"
    outside.write_bytes(JPEG)
    (root / "s1" / "a.jpg").write_bytes(JPEG)
    (root / "s1" / "log.mcap").write_bytes(b"\x89MCAP0\r\n")
    (root / "s1" / "run.sh").write_text("rm -rf /")
    os.symlink(outside, root / "s1" / "link.jpg")
    assert classify_upload(root, root / "s1" / "a.jpg") is None
    assert classify_upload(root, root / "s1" / "log.mcap") is None
    assert classify_upload(root, "s1/a.jpg") is None
    assert "symlink" in classify_upload(root, root / "s1" / "link.jpg")
    assert "'..'" in classify_upload(root, root / "s1" / ".." / ".." / "secret.jpg")
    assert "escapes" in classify_upload(root, outside)
    assert "not an image or MCAP" in classify_upload(root, root / "s1" / "run.sh")
    st = survey_state(root / "s1", root, quiet_s=0.0)
    assert st.accepted == ["a.jpg", "log.mcap"]
    assert set(st.refused) == {"link.jpg", "run.sh"}
    # a symlinked survey folder is refused whole
    os.symlink(root / "s1", root / "s2")
    assert survey_state(root / "s2", root, 0.0).reason.startswith("survey folder refused: symlink")


def test_completeness_by_marker_or_quiet_time(tmp_path: Path) -> None:
    root = tmp_path / "up"
    s = root / "s1"
    s.mkdir(parents=True)
    assert not survey_state(s, root, 60.0).complete  # empty
    (s / "a.jpg").write_bytes(JPEG)
    now = time.time()
    st = survey_state(s, root, 60.0, now=now)
    assert not st.complete and "quiet time" in st.reason
    assert survey_state(s, root, 60.0, now=now + 61).complete
    # quiet time counts from the latest change of the file or of the folder (an entry added or renamed)
    os.utime(s / "a.jpg", (now - 30, now - 30))
    os.utime(s, (now - 30, now - 30))
    assert not survey_state(s, root, 60.0, now=now).complete
    assert survey_state(s, root, 60.0, now=now + 31).complete
    (s / ".complete").touch()
    st = survey_state(s, root, 60.0, now=now)
    assert st.complete and ".complete" in st.reason and st.accepted == ["a.jpg"]
    # a partial upload's hidden temp file is neither accepted nor refused
    (s / ".b.jpg.part").write_bytes(b"12")
    assert survey_state(s, root, 60.0, now=now).accepted == ["a.jpg"]


def test_stage_upload_links_only_accepted_files_and_leaves_upload(tmp_path: Path) -> None:
    root = tmp_path / "up"
    s = root / "s1"
    s.mkdir(parents=True)
    (s / "a.jpg").write_bytes(JPEG)
    (s / "b.JPG").write_bytes(JPEG)
    (s / "notes.txt").write_text("x")
    os.symlink(tmp_path / "elsewhere.jpg", s / "c.jpg")
    before = sorted(p.name for p in s.iterdir())
    images, mcap = stage_upload(survey_state(s, root, 0.0), tmp_path / "run" / "upload")
    assert mcap is None and sorted(p.name for p in images.iterdir()) == ["a.jpg", "b.JPG"]
    assert sorted(p.name for p in s.iterdir()) == before and (s / "a.jpg").read_bytes() == JPEG
    m = root / "s2"
    m.mkdir()
    (m / "flight.mcap").write_bytes(b"x")
    _, mcap = stage_upload(survey_state(m, root, 0.0), tmp_path / "run2" / "upload")
    assert mcap is not None and mcap.name == "flight.mcap"


def test_claims_and_processed_markers(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "a" / "s1"
    assert claim(run) and not claim(run)  # the second claimant loses
    release(run)
    assert claim(run)
    mark_processed(run, {"images": 3})
    assert is_processed(run) and not claim(run) and not (run / ".claimed").exists()
    # a stale claim (crashed run) can be taken over
    run2 = tmp_path / "runs" / "a" / "s2"
    run2.mkdir(parents=True)
    (run2 / ".claimed").write_text(json.dumps({"t": time.time() - 100}))
    os.utime(run2 / ".claimed", (time.time() - 100, time.time() - 100))  # its heartbeat stopped 100 s ago
    assert not claim(run2, stale_s=1000) and claim(run2, stale_s=10)


def test_pending_and_summary_across_surveys(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path, quiet_s=60.0))
    up = reg.site("tower-a").survey_root
    for name in ("2026-11-01", "2026-12-01", "2026-12-02"):
        (up / name).mkdir(parents=True)
        (up / name / "a.jpg").write_bytes(JPEG)
    (up / "2026-11-01" / ".complete").touch()
    (up / "2026-12-01" / ".complete").touch()
    assert [(s, st.name) for s, st in pending_surveys(reg)] == [
        ("tower-a", "2026-11-01"),
        ("tower-a", "2026-12-01"),
    ]
    assert [st.complete for st in list_surveys(reg.site("tower-a"), reg.quiet_s)] == [True, True, False]
    # fake two finished runs with known numbers, one failed
    for name, scale, px in (("2026-11-01", 0.0101, 2.5), ("2026-12-01", 0.0102, 1.5)):
        d = reg.run_dir("tower-a", name)
        d.mkdir(parents=True)
        (d / "alignment.json").write_text(json.dumps({"scale": scale}))
        (d / "metrics.json").write_text(
            json.dumps(
                {
                    "stages": {
                        "init": {"rmse_px": {"mean": 40.0}},
                        "fine": {"rmse_px": {"mean": px}, "rmse_cm": {"mean": px * 2}},
                    }
                }
            )
        )
        (d / "survey.json").write_text(json.dumps({"images": [{}, {}, {}]}))
        mark_processed(d, {})
    failed = reg.run_dir("tower-a", "2026-12-02")
    failed.mkdir(parents=True)
    (failed / "run.json").write_text(
        json.dumps({"stages": {"survey": {"status": "ok"}, "sfm": {"status": "failed"}}})
    )
    assert [st.name for _, st in pending_surveys(reg)] == []
    rows = summarize_site(reg, "tower-a")
    assert [(r.survey, r.status) for r in rows] == [
        ("2026-11-01", "processed"),
        ("2026-12-01", "processed"),
        ("2026-12-02", "failed"),
    ]
    assert rows[1].scale == pytest.approx(0.0102) and rows[1].rmse_px["fine"] == 1.5 and rows[1].images == 3
    md = summary_markdown("tower-a", rows)
    assert "| 2026-12-01 | processed |" in md and "| fine | 1.50 | 3.00 |" in md
    path = write_site_summary(reg, "tower-a")
    assert path.read_text() == md and len(json.loads((path.parent / "summary.json").read_text())) == 3
