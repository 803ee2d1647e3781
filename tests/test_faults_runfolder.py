"""Issue 15, rows 1, 4 and 12 (run folder part): the run folder belongs to the run and tells the truth.

A foreign file in ``sfm/``, ``dense/`` or ``work/sfm/`` survives re-runs byte for byte; a folder that is
neither new, empty nor bim-align's is refused before any work; ``run.json`` carries the run's status and
id, and a failed run leaves no earlier run's output looking like its own; a killed run's temporary
files are swept at the next start. COLMAP and the MVS are stubbed where they would cost minutes: the
run-folder code of ``run_sfm``/``run_dense`` around them is the real one.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

import bim_align.io.images as images_mod
import bim_align.reconstruct.dense as dense_mod
import bim_align.reconstruct.sfm as sfm_mod
from bim_align.artifacts import ImageRecord, SurveyArtifact
from bim_align.errors import InputError
from bim_align.evaluate.report import provenance_rows
from bim_align.hashing import sha256_file
from bim_align.run_folder import (
    EXIT_CODES,
    FAILED,
    INTERRUPTED,
    MANIFEST,
    NEEDS_REVIEW,
    OK,
    RUNNING,
    RunFolder,
    atomic_dir,
    exit_code,
    needs_review,
    run_status,
    scratch_dir,
    sweep_leftovers,
)

NAMES = [f"IMG_{i:04d}.jpg" for i in range(3)]
FOREIGN = {
    "sfm/thesis.docx": b"PK\x03\x04 a thesis, not ours",
    "dense/notes.txt": b"pilot notes\n",
    "work/sfm/data.csv": b"a,b\n1,2\n",
    "work/colmap_mvs/readme.md": b"# mine\n",
}


def _plant(root: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(data)


def _age(root: Path, seconds: float = 3600) -> None:
    """Make everything under ``root`` look written ``seconds`` ago (leftovers of a killed run)."""
    t = time.time() - seconds
    for p in [root, *root.rglob("*")]:
        os.utime(p, (t, t), follow_symlinks=False)


def _intact(root: Path, files: dict[str, bytes]) -> None:
    for rel, data in files.items():
        assert (root / rel).read_bytes() == data, f"{rel} was changed or deleted"


# --- the one mechanism: atomic_dir / scratch_dir ---------------------------------------------------


def test_atomic_dir_replaces_only_its_own_files(tmp_path: Path) -> None:
    out = tmp_path / "dense"
    with atomic_dir(out) as tmp:
        (tmp / "depth").mkdir()
        for n in ("a", "b"):
            (tmp / "depth" / f"{n}.npy").write_bytes(b"run1 " + n.encode())
        (tmp / "dense.ply").write_bytes(b"run1")
    assert json.loads((out / MANIFEST).read_text())["files"] == ["dense.ply", "depth/a.npy", "depth/b.npy"]
    _plant(tmp_path, {"dense/notes.txt": b"mine", "dense/depth/mine.npy": b"mine too"})

    with atomic_dir(out) as tmp:  # the second run writes fewer depth maps
        (tmp / "depth").mkdir()
        (tmp / "depth" / "a.npy").write_bytes(b"run2 a")
        (tmp / "dense.ply").write_bytes(b"run2")
    assert (out / "dense.ply").read_bytes() == b"run2" and (out / "depth" / "a.npy").read_bytes() == b"run2 a"
    assert not (out / "depth" / "b.npy").exists()  # ours, not written again: gone
    _intact(tmp_path, {"dense/notes.txt": b"mine", "dense/depth/mine.npy": b"mine too"})

    with pytest.raises(RuntimeError), atomic_dir(out) as tmp:  # a failing stage changes nothing
        (tmp / "dense.ply").write_bytes(b"half")
        raise RuntimeError("MVS crashed")
    assert (out / "dense.ply").read_bytes() == b"run2"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".dense.")]


def test_atomic_dir_on_a_folder_it_never_wrote_keeps_everything(tmp_path: Path) -> None:
    out = tmp_path / "sfm"
    _plant(tmp_path, {"sfm/old_model.bin": b"someone's", "sfm/cameras.bin": b"will be replaced"})
    with atomic_dir(out) as tmp:
        (tmp / "cameras.bin").write_bytes(b"ours")
    assert (out / "cameras.bin").read_bytes() == b"ours"  # a contract name is ours to write
    _intact(tmp_path, {"sfm/old_model.bin": b"someone's"})


def test_scratch_dir_clears_its_own_entries_only(tmp_path: Path) -> None:
    work = tmp_path / "work" / "sfm"
    _plant(tmp_path, {"work/sfm/database.db": b"legacy db", "work/sfm/data.csv": b"a,b\n"})
    with scratch_dir(work, ("database.db", "models")) as w:
        assert not (w / "database.db").exists()  # a stale database must not mix in old images
        (w / "database.db").write_bytes(b"db")
        (w / "models" / "0").mkdir(parents=True)
        (w / "extra.log").write_text("made by the stage")
    assert sorted(json.loads((work / MANIFEST).read_text())["entries"]) == [
        "database.db",
        "extra.log",
        "models",
    ]
    with pytest.raises(RuntimeError), scratch_dir(work, ("database.db", "models")) as w:
        assert not (w / "extra.log").exists() and not (w / "models").exists()
        raise RuntimeError("mapper crashed")
    _intact(tmp_path, {"work/sfm/data.csv": b"a,b\n"})


# --- the stage functions that wrote whole folders --------------------------------------------------


def _survey(tmp_path: Path) -> SurveyArtifact:
    photos = tmp_path / "photos"
    photos.mkdir(exist_ok=True)
    recs = []
    for n in NAMES:
        cv2.imwrite(str(photos / n), np.full((240, 320, 3), 90, np.uint8))
        recs.append(
            ImageRecord(
                name=n,
                sha256=sha256_file(photos / n),
                width=320,
                height=240,
                bytes=(photos / n).stat().st_size,
            )
        )
    return SurveyArtifact(run_dir=str(tmp_path / "run"), image_dir=str(photos), images=recs)


def _reconstruction(folder: Path, shift: float = 0.0):
    """A 3-view COLMAP model (what incremental mapping would return), from a text model."""
    import pycolmap

    folder.mkdir(parents=True, exist_ok=True)
    pts = [(0, 0, 5), (1, 0, 5), (0, 1, 5), (1, 1, 6)]
    (folder / "cameras.txt").write_text("1 PINHOLE 320 240 300 300 160 120\n")
    lines = []
    for k, name in enumerate(NAMES, start=1):
        tx = -0.3 * (k - 1) + shift
        lines.append(f"{k} 1 0 0 0 {tx} 0 0 1 {name}")
        lines.append(
            " ".join(
                f"{300 * (x + tx) / z + 160} {300 * y / z + 120} {i + 1}" for i, (x, y, z) in enumerate(pts)
            )
        )
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    (folder / "points3D.txt").write_text(
        "\n".join(f"{i + 1} {x} {y} {z} 128 128 128 0.5 1 {i} 2 {i} 3 {i}" for i, (x, y, z) in enumerate(pts))
        + "\n"
    )
    return pycolmap.Reconstruction(str(folder))


def _stub_colmap_and_mvs(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, depth_names: list[list[str]]
) -> None:
    """COLMAP's extraction/matching/mapping and the torch MVS replaced by instant stand-ins that write
    what they would (a database, models/0, dense.ply and depth maps); call k writes depth_names[k]."""
    calls = {"map": 0, "mvs": 0}

    def extract(db, *a, **k):
        Path(db).write_bytes(b"sqlite")
        return []

    def fake_map(db, image_dir, out, cfg, n_images):
        (out / "0").mkdir(parents=True, exist_ok=True)
        calls["map"] += 1
        return {0: _reconstruction(tmp_path / f"model{calls['map']}", shift=0.01 * calls["map"])}, {
            "mapper": "incremental"
        }

    def fake_mvs(survey, model, cfg, out, device):
        names = depth_names[min(calls["mvs"], len(depth_names) - 1)]
        calls["mvs"] += 1
        pts = np.random.default_rng(calls["mvs"]).normal(size=(50, 3))
        dense_mod.write_ply(out / "dense.ply", pts, np.full((50, 3), 128, np.uint8))
        (out / "depth").mkdir()
        for n in names:
            np.save(out / "depth" / f"{Path(n).stem}.npy", np.ones((240, 320), np.float32))
        return len(pts), {}

    monkeypatch.setattr(sfm_mod, "_extract", extract)
    monkeypatch.setattr(sfm_mod, "_match", lambda *a, **k: {"matcher": "exhaustive"})
    monkeypatch.setattr(sfm_mod, "_map", fake_map)
    monkeypatch.setattr(dense_mod, "_torch_mvs", fake_mvs)


def test_sfm_and_dense_reruns_keep_foreign_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bim_align.reconstruct.config import DenseConfig, SfmConfig

    _stub_colmap_and_mvs(monkeypatch, tmp_path, [NAMES, NAMES[:2]])
    survey = _survey(tmp_path)
    run = RunFolder(tmp_path / "run")
    _plant(run.root, FOREIGN)
    cfg, dcfg = SfmConfig(), DenseConfig(method="torch_mvs")
    for _ in range(2):
        recon = sfm_mod.run_sfm(survey, cfg, run)
        dense = dense_mod.run_dense(survey, recon, dcfg, run)
        assert recon.registered == 3 and dense.n_points == 50
        _intact(run.root, FOREIGN)
    # the second run's own outputs replaced the first's, and its stale depth map is gone
    assert recon.files["images"].sha256 == sha256_file(run.sfm_dir / "images.bin")
    assert sorted(p.name for p in (run.dense_dir / "depth").iterdir()) == ["IMG_0000.npy", "IMG_0001.npy"]
    assert (run.work_dir / "sfm" / "database.db").read_bytes() == b"sqlite"


def test_report_replaces_only_its_own_plots(tmp_path: Path) -> None:
    from bim_align.evaluate.report import write_report

    run = RunFolder(tmp_path / "run")
    run.start({"seed": 0}, "cpu")
    _plant(run.root, {"report_files/my_sketch.png": b"mine", "report_files/stage_times.png": b"an old plot"})
    art = write_report(run.root, overlays=False)
    assert not (run.root / "report_files" / "stage_times.png").exists()  # ours, not drawn this time
    _intact(run.root, {"report_files/my_sketch.png": b"mine"})
    assert not any("my_sketch" in ref.path for ref in art.files.values())
    assert f"run `{run.run_id}`" in run.report_md.read_text()


# --- claiming the folder ------------------------------------------------------------------------------


def test_a_folder_another_live_run_holds_is_refused_until_that_run_ends(tmp_path: Path) -> None:
    import subprocess
    import sys

    from bim_align.run_folder import release_run_folder

    out = tmp_path / "run"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            (
                "import sys; from bim_align.run_folder import RunFolder; "
                f"RunFolder.claim_for_run({str(out)!r}); print('held', flush=True); sys.stdin.readline()"
            ),
        ],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(
            InputError,
            match=rf"output folder .*run is in use by another bim-align run \(process {holder.pid}\)",
        ):
            RunFolder.claim_for_run(out)
    finally:
        holder.communicate("\n", timeout=30)  # it ends: the kernel drops its lock, nothing stale is left
    run = RunFolder.claim_for_run(out)
    RunFolder.claim_for_run(
        out
    )  # the same process claiming again (a rerun in one service worker) is no conflict
    run.start({}, "cpu")
    run.finish("ok")  # finishing lets go: another process may take the folder now
    probe = f"from bim_align.run_folder import RunFolder; RunFolder.claim_for_run({str(out)!r})"
    assert subprocess.run([sys.executable, "-c", probe], capture_output=True, check=False).returncode == 0
    release_run_folder(out)


def test_claim_refuses_a_folder_that_is_not_a_run_folder(tmp_path: Path) -> None:
    RunFolder.claim_for_run(tmp_path / "new")  # new: created
    assert (tmp_path / "new").is_dir()
    RunFolder.claim_for_run(tmp_path / "new")  # empty
    thesis = tmp_path / "docs"
    _plant(thesis, {"thesis.docx": b"x", "figures/a.png": b"y"})
    with pytest.raises(
        InputError,
        match=r"output folder .*docs is not empty and is not a bim-align run folder"
        r".*figures, thesis.docx",
    ):
        RunFolder.claim_for_run(thesis)
    with pytest.raises(InputError, match="is a file"):
        RunFolder.claim_for_run(thesis / "thesis.docx")
    _plant(tmp_path, {"other/run.json": b'{"name": "a web app"}'})
    with pytest.raises(InputError, match="run.json that bim-align did not write"):
        RunFolder.claim_for_run(tmp_path / "other")
    # hidden markers (the service's .claimed, Prefect's home) and the run's own photo folder are fine
    _plant(tmp_path, {"svc/.claimed": b"{}", "svc/.prefect/home/db": b"", "svc/upload/IMG_0000.jpg": b"j"})
    RunFolder.claim_for_run(tmp_path / "svc", inputs=[tmp_path / "svc" / "upload"])
    with pytest.raises(InputError, match="holds upload"):
        RunFolder.claim_for_run(tmp_path / "svc")
    # a folder bim-align wrote, this version or an older one (no "tool" marker yet)
    run = RunFolder(tmp_path / "mine")
    run.start({"seed": 0}, "cpu")
    _plant(run.root, {"alignment.json": b"{}"})
    RunFolder.claim_for_run(run.root)
    _plant(
        tmp_path,
        {
            "legacy/run.json": json.dumps({"config": {}, "stages": {}, "versions": {}}).encode(),
            "legacy/sfm/cameras.bin": b"",
        },
    )
    RunFolder.claim_for_run(tmp_path / "legacy")


# --- status, run id, stale outputs ----------------------------------------------------------------------


def _record_full_run(run: RunFolder, confidence: str = "high") -> str:
    """What a finished run leaves: its outputs, named by its stages' artifacts."""
    rid = run.start({"seed": 0}, "cpu")
    _plant(run.root, {"survey.json": b"{}", "overlays/fine/IMG_0000.jpg": b"jpeg", "report.md": b"# report"})
    run.write_json(
        run.alignment_json, {"bim_to_sfm": np.eye(4).tolist(), "confidence": {"level": confidence}}
    )
    for stage, rel in (
        ("survey", "survey.json"),
        ("fine-alignment", "alignment.json"),
        ("report", "report.md"),
        ("report", "overlays/fine/IMG_0000.jpg"),
    ):
        p = run.root / rel
        run.record_stage(
            stage, "ok", 1.0, outputs={rel: {"sha256": sha256_file(p), "bytes": p.stat().st_size}}
        )
    return rid


def test_status_run_id_and_stale_outputs_set_aside(tmp_path: Path) -> None:
    run = RunFolder(tmp_path / "run")
    rid1 = _record_full_run(run)
    assert run_status(run.root) == RUNNING and run.read_log()["tool"] == "bim-align"
    assert json.loads(run.alignment_json.read_text())["run_id"] == rid1
    assert run.finish(OK) == OK and exit_code(run.root) == EXIT_CODES[OK] == 0
    _plant(run.root, {"overlays/fine/my_markup.jpg": b"mine", "report_notes.txt": b"mine"})

    # run 2 re-uses the survey from cache and fails before the alignment
    rid2 = run.start({"seed": 0}, "cpu")
    log = run.read_log()
    assert log["status"] == RUNNING and log["stages"] == {} and rid2 != rid1
    assert log["previous_runs"][-1] == {
        "run_id": rid1,
        "status": OK,
        "started": log["previous_runs"][-1]["started"],
        "finished": log["previous_runs"][-1]["finished"],
        "stages": {"survey": "ok", "fine-alignment": "ok", "report": "ok"},
    }
    sv = run.root / "survey.json"
    run.record_stage(
        "survey", "cached", 0.1, outputs={"survey.json": {"sha256": sha256_file(sv), "bytes": 2}}
    )
    run.record_stage("sfm", "failed", 0.1, error="StageError: too few images")
    # what the report of this run says about its files: only the survey, produced by run 1
    assert provenance_rows(run.read_log()) == [
        ["`survey.json`", "survey", f"`{rid1}` (served from cache)", sha256_file(sv)[:12]]
    ]
    assert run.finish(FAILED, error="StageError: too few images") == FAILED
    log = run.read_log()
    assert log["status"] == FAILED and log["error"].startswith("StageError") and exit_code(run.root) == 1
    # nothing of run 1 downstream of the failure is left looking like run 2's
    for rel in ("alignment.json", "report.md", "overlays/fine/IMG_0000.jpg"):
        assert not (run.root / rel).exists()
        assert (run.stale_dir / rid1 / rel).is_file()
    assert log["stale"] == {f".stale/{rid1}": ["alignment.json", "overlays/fine/IMG_0000.jpg", "report.md"]}
    assert sv.is_file() and log["files"]["survey.json"]["run_id"] == rid1  # confirmed from cache
    _intact(run.root, {"overlays/fine/my_markup.jpg": b"mine", "report_notes.txt": b"mine"})


def test_outputs_set_aside_come_back_for_a_cache_hit(tmp_path: Path) -> None:
    run = RunFolder(tmp_path / "run")
    rid1 = _record_full_run(run)
    run.finish(OK)
    want = {
        "alignment.json": {
            "sha256": sha256_file(run.alignment_json),
            "bytes": run.alignment_json.stat().st_size,
        }
    }
    # a run that only read the survey from cache (stop_after="survey") leaves run 1's outputs consistent
    run.start({"seed": 0}, "cpu")
    sv = run.root / "survey.json"
    run.record_stage(
        "survey", "cached", 0.1, outputs={"survey.json": {"sha256": sha256_file(sv), "bytes": 2}}
    )
    assert run.finish(OK) == OK and run.alignment_json.is_file() and "stale" not in run.read_log()
    run.start({"seed": 0}, "cpu")
    run.finish(INTERRUPTED)  # Ctrl-C before anything: run 1's alignment is set aside
    assert not run.alignment_json.exists() and (run.stale_dir / rid1 / "alignment.json").is_file()
    assert run.restore_stale({"report.md": {"sha256": "0" * 64, "bytes": 8}}) == []  # other bytes: stays
    assert run.restore_stale(want) == ["alignment.json"]  # a later cache hit on the same result
    assert sha256_file(run.alignment_json) == want["alignment.json"]["sha256"]
    assert not (run.stale_dir / rid1 / "alignment.json").exists()


def test_a_file_changed_after_the_run_is_left_alone(tmp_path: Path) -> None:
    run = RunFolder(tmp_path / "run")
    _record_full_run(run)
    run.finish(OK)
    run.report_md.write_text("# my own edits")  # someone's now
    run.start({"seed": 0}, "cpu")
    run.finish(FAILED)
    assert run.report_md.read_text() == "# my own edits" and not run.alignment_json.exists()


def test_needs_review_and_interrupted(tmp_path: Path) -> None:
    assert needs_review({"confidence": {"level": "low"}}) and not needs_review(
        {"confidence": {"level": "high"}}
    )
    assert not needs_review({}) and not needs_review(None)
    run = RunFolder(tmp_path / "run")
    _record_full_run(run, confidence="low")
    assert run.finish(OK) == NEEDS_REVIEW and exit_code(run.root) == 3
    run.start({"seed": 0}, "cpu")  # killed (kill -9): no finish
    run.start({"seed": 0}, "cpu")
    prev = run.read_log()["previous_runs"][-1]
    assert prev["status"] == INTERRUPTED and "killed" in prev["note"]
    assert run.finish(INTERRUPTED) == INTERRUPTED and exit_code(run.root) == 130
    assert run_status(tmp_path / "nowhere") == FAILED


def test_leftovers_of_a_killed_run_are_swept(tmp_path: Path) -> None:
    run = RunFolder(tmp_path / "run")
    leftovers = [
        ".run.json.1a2b3c4d.tmp",
        "dense/.dense.0badc0de.tmp.ply",
        ".sfm.12345678.old/cameras.bin",
        ".dense.deadbeef.tmp/depth/a.npy",
        "priors/masks/M0/.IMG_0001.abcdef01.tmp.png",
    ]
    kept = {
        ".prefect/results/.x.12345678.tmp": b"prefect's",
        "notes.tmp": b"a",
        ".draft.tmp": b"b",
        "dense/notes.1a2b3c4d.tmp": b"c",
        ".stale/r1/.a.12345678.tmp": b"d",
    }
    _plant(run.root, {rel: b"partial" for rel in leftovers})
    _plant(run.root, kept)
    assert sweep_leftovers(run.root) == []  # just written: could be a live write, left for now
    _age(run.root)
    removed = sweep_leftovers(run.root)
    assert sorted(p.relative_to(run.root).parts[-1] for p in removed) == sorted(
        [
            ".run.json.1a2b3c4d.tmp",
            ".dense.0badc0de.tmp.ply",
            ".sfm.12345678.old",
            ".dense.deadbeef.tmp",
            ".IMG_0001.abcdef01.tmp.png",
        ]
    )
    _intact(run.root, kept)
    _plant(run.root, {"work/sfm/.database.db.0123abcd.tmp": b"x"})
    _age(run.root)
    run.start({"seed": 0}, "cpu")  # the start of a run sweeps
    assert not (run.work_dir / "sfm" / ".database.db.0123abcd.tmp").exists()


# --- through the survey flow ------------------------------------------------------------------------------


def _photos(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in NAMES:
        cv2.imwrite(
            str(folder / n), cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (320, 240))
        )
    return folder


def _bim(path: Path) -> Path:
    path.write_text("v 0 0 0\nv 1000 0 0\nv 0 1000 0\nv 0 0 1000\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    return path


@pytest.mark.usefixtures("prefect_harness")
def test_flow_refuses_a_foreign_out_folder_before_any_work(tmp_path: Path, monkeypatch) -> None:
    from flows.survey import survey_flow

    calls = []
    monkeypatch.setattr(images_mod, "scan_survey", lambda *a, **k: calls.append(1))
    out = tmp_path / "Documents"
    _plant(out, {"thesis.docx": b"x"})
    with pytest.raises(InputError, match="Documents is not empty and is not a bim-align run folder"):
        survey_flow(
            images=str(_photos(tmp_path / "photos")),
            bim=[str(_bim(tmp_path / "b.obj"))],
            out=str(out),
            preset="quick",
            stop_after="survey",
        )
    assert calls == [] and sorted(p.name for p in out.iterdir()) == ["thesis.docx"]  # not even .prefect/


@pytest.mark.usefixtures("prefect_harness")
def test_flow_reruns_keep_foreign_files_and_tell_the_truth(tmp_path: Path, monkeypatch) -> None:
    """SfM and dense twice in one folder (the second with another config, so both really re-run), with
    someone's files in sfm/, dense/, work/sfm/; then a failing third run; then an interrupted one."""
    from flows.survey import survey_flow

    _stub_colmap_and_mvs(monkeypatch, tmp_path, [NAMES, NAMES[:2]])
    photos, bim, out = _photos(tmp_path / "photos"), _bim(tmp_path / "b.obj"), tmp_path / "run"
    kw: dict = {
        "images": str(photos),
        "bim": [str(bim)],
        "out": str(out),
        "preset": "quick",
        "stop_after": "dense",
        "isolate": False,
    }
    r1 = survey_flow(**kw)
    assert r1["status"] == OK and r1["stages"]["dense"]["status"] == "ok"
    _plant(out, FOREIGN)
    _plant(out, {".dense.0badc0de.tmp/dense.ply": b"left by kill -9"})
    _age(out)
    r2 = survey_flow(**kw, overrides={"sfm": {"max_num_features": 1000}})
    assert r2["stages"]["sfm"]["status"] == "ok" and r2["stages"]["dense"]["status"] == "ok"
    _intact(out, FOREIGN)
    assert not (out / ".dense.0badc0de.tmp").exists()
    log = RunFolder(out).read_log()
    assert log["status"] == OK and log["run_id"] == r2["run_id"] != r1["run_id"]
    assert {log["files"][f"sfm/{n}.bin"]["run_id"] for n in ("cameras", "images", "points3D")} == {
        r2["run_id"]
    }
    assert log["files"]["survey.json"]["run_id"] == r1["run_id"]  # served from cache, produced by run 1
    assert log["georef"]["registered"] is False and "GPS" in log["georef"]["reason"]  # photos without GPS
    assert sorted(p.name for p in (out / "dense" / "depth").iterdir()) == ["IMG_0000.npy", "IMG_0001.npy"]

    # run 3 (another config) fails in SfM: run 2's sfm/dense outputs are set aside, someone's files stay
    from bim_align.errors import StageError

    monkeypatch.setattr(sfm_mod, "_map", _raise(StageError("SfM registered no image")))
    with pytest.raises(StageError, match="no image"):
        survey_flow(**kw, overrides={"sfm": {"max_num_features": 999}})
    log = RunFolder(out).read_log()
    assert log["status"] == FAILED and "no image" in log["error"]
    assert {k: v["status"] for k, v in log["stages"].items()} == {"survey": "cached", "sfm": "failed"}
    assert "georef" not in log  # run 2's frame is not this run's
    assert not (out / "sfm" / "images.bin").exists() and not (out / "dense" / "dense.ply").exists()
    assert (out / ".stale" / r2["run_id"] / "sfm" / "images.bin").is_file()
    _intact(out, FOREIGN)
    assert run_status(out) == FAILED and exit_code(out) == 1

    # Ctrl-C during a stage: interrupted
    monkeypatch.setattr(sfm_mod, "_map", _raise(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        survey_flow(**kw, overrides={"sfm": {"max_num_features": 998}})
    assert run_status(out) == INTERRUPTED and exit_code(out) == 130


def _raise(exc: BaseException):
    def fail(*a, **k):
        raise exc

    return fail
