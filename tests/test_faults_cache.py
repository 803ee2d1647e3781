"""Issue 15, cache and runtime: a cache that cannot lie, results that cannot run code, retries that
mean it, a verified kernel cache, and an ephemeral Prefect server that dies with its parent.

The flow tests share the session's Prefect harness; everything else is plain Python.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


# --- helpers --------------------------------------------------------------------------------------


def _box_obj(path: Path, size: float = 10.0, nan: bool = False) -> Path:
    """A closed box of ``size`` metres as OBJ (12 triangles); ``nan`` breaks one vertex."""
    s = size
    v = [(0, 0, 0), (s, 0, 0), (s, s, 0), (0, s, 0), (0, 0, s), (s, 0, s), (s, s, s), (0, s, s)]
    f = [
        (1, 2, 3),
        (1, 3, 4),
        (5, 6, 7),
        (5, 7, 8),
        (1, 2, 6),
        (1, 6, 5),
        (2, 3, 7),
        (2, 7, 6),
        (3, 4, 8),
        (3, 8, 7),
        (4, 1, 5),
        (4, 5, 8),
    ]
    lines = [f"v {x} {y} {z}" for x, y, z in v]
    if nan:
        lines[6] = "v nan nan nan"
    path.write_text("\n".join(lines + [f"f {a} {b} {c}" for a, b, c in f]) + "\n")
    return path


def _photos(folder: Path, n: int = 6) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(
            str(folder / f"IMG_{i:04d}.jpg"),
            cv2.resize(rng.integers(0, 255, (30, 40, 3), dtype=np.uint8), (320, 240)),
        )
    return folder


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    st = Path(f"/proc/{pid}/stat")
    return not (st.is_file() and st.read_text().split(")")[-1].split()[0] == "Z")


def _wait_for(pred, timeout: float) -> bool:
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return True
        time.sleep(0.1)
    return bool(pred())


class _Boom:
    """Unpickling this runs ``os.system`` (creates the marker file): a stand-in for any payload."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def crash_unless_marker(marker: str) -> str:
    """Runs in an isolated stage process: a native crash (SIGSEGV) the first time, a result after."""
    if not Path(marker).exists():
        Path(marker).write_text("crashed once")
        import ctypes

        ctypes.string_at(0)
    return "recovered"


# --- 1. outputs of a cached result must still hold what it recorded --------------------------------


def _pipeline_flow():
    from prefect import flow

    @flow(name="bim-align-cache-test", validate_parameters=False)
    def load_bim_once(out: str, bim: str) -> dict:
        """One real load-bim stage through the survey flow's stage runner (its cache check included)."""
        from bim_align.config import resolve_config
        from bim_align.run_folder import RunFolder
        from flows.survey import DEFAULT_TIMEOUTS_S, _Pipeline
        from tasks import stages as T

        cfg = resolve_config("quick", None, {"bim": {"units": "m"}})
        run = RunFolder(out)
        run.start(cfg, "cpu")
        p = _Pipeline(run, "cache-test", DEFAULT_TIMEOUTS_S, isolate=False, stop_after=None)
        art = p.call("load-bim", T.load_bim_task, paths=[Path(bim)], cfg=cfg.bim, run=run)
        return {"status": p.stages["load-bim"]["status"], "art": art}

    return load_bim_once


@pytest.mark.usefixtures("prefect_harness")
def test_cached_stage_whose_output_was_rewritten_is_recomputed(tmp_path) -> None:
    """Row 2: a run with other inputs rewrote bim/mesh.npz; the cached load-bim result names it with
    its old sha256, so the next run with the first inputs must load the BIM again, not serve it."""
    from bim_align.hashing import sha256_file

    load_bim_once = _pipeline_flow()
    good, other = _box_obj(tmp_path / "good.obj", 10.0), _box_obj(tmp_path / "other.obj", 25.0)
    out = str(tmp_path / "run")
    r1 = load_bim_once(out, str(good))
    npz = r1["art"].path("npz")
    good_sha = sha256_file(npz)
    assert r1["status"] == "ok"
    assert load_bim_once(out, str(good))["status"] == "cached"  # nothing changed: served from cache

    assert load_bim_once(out, str(other))["status"] == "ok"  # another BIM, same folder
    assert sha256_file(npz) != good_sha
    r3 = load_bim_once(out, str(good))
    assert r3["status"] == "ok", "served a cached result over another run's mesh.npz"
    assert sha256_file(npz) == good_sha == r3["art"].files["npz"].sha256
    assert load_bim_once(out, str(good))["status"] == "cached"

    # The sequence: a NaN BIM (refused, or loaded) and then the good one again.
    with contextlib.suppress(Exception):  # refusing it is right too; what matters is the next run
        load_bim_once(out, str(_box_obj(tmp_path / "nan.obj", nan=True)))
    r5 = load_bim_once(out, str(good))
    assert sha256_file(npz) == good_sha == r5["art"].files["npz"].sha256
    with np.load(npz) as d:
        assert np.isfinite(d["vertices"]).all()


def test_stale_outputs_tells_a_later_stage_rewrite_from_a_stale_file(tmp_path) -> None:
    """alignment.json is rewritten by init, icp, coarse, fine: a later stage's rewrite keeps the earlier
    stages' cache valid; a rewrite by the same or an earlier stage (a run with other inputs) does not."""
    from bim_align.artifacts import Artifact
    from tasks.runtime import record_outputs, stale_outputs

    order = ("initial-alignment", "icp", "coarse-alignment", "fine-alignment")
    f = tmp_path / "alignment.json"

    def stage_writes(stage: str, content: str) -> Artifact:
        f.write_text(content)
        art = Artifact(run_dir=str(tmp_path))
        art.add_file("alignment", f)
        record_outputs(stage, art, order)
        return art

    init = stage_writes("initial-alignment", '{"stages": ["init"]}')
    assert stale_outputs("initial-alignment", init, order) == {}
    fine = stage_writes("fine-alignment", '{"stages": ["init", "fine"]}')
    assert stale_outputs("initial-alignment", init, order) == {}  # superseded by a later stage
    assert stale_outputs("fine-alignment", fine, order) == {}
    stage_writes("initial-alignment", '{"stages": ["init from other inputs"]}')
    assert stale_outputs("fine-alignment", fine, order) == {"alignment": "changed"}
    assert stale_outputs("initial-alignment", init, order) == {"alignment": "changed"}
    # written behind the pipeline's back (no ledger entry): stale for everyone
    f.write_text('{"edited": true}')
    assert stale_outputs("initial-alignment", init, order) == {"alignment": "changed"}
    f.unlink()
    assert stale_outputs("fine-alignment", fine, order) == {"alignment": "missing"}
    assert stale_outputs("report", {"not": "an artifact"}, order) == {}


def test_file_check_trusts_an_unchanged_stamp_and_hashes_anything_else(tmp_path, monkeypatch) -> None:
    from bim_align import hashing
    from bim_align.artifacts import FileRef

    p = tmp_path / "cloud.ply"
    p.write_bytes(b"A" * 4096)
    ref = FileRef.of(p, tmp_path)
    assert ref.stamp is not None and ref.stamp[0] == 4096 == ref.bytes

    calls = []
    real = hashing.sha256_file
    monkeypatch.setattr(hashing, "sha256_file", lambda *a, **k: calls.append(a) or real(*a, **k))
    hashing._MEMO.clear()
    assert ref.current_sha256(tmp_path) == ref.sha256 and calls == []  # unchanged: not read again
    os.utime(p, ns=(time.time_ns(), time.time_ns() + 10**9))  # touched, same bytes
    assert ref.current_sha256(tmp_path) == ref.sha256 and len(calls) == 1
    # same size, mtime put back: the ctime (which user space cannot set) still gives it away
    st = p.stat()
    time.sleep(0.02)
    with open(p, "r+b") as fh:
        fh.write(b"B")
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert p.stat().st_mtime_ns == st.st_mtime_ns and p.stat().st_size == st.st_size
    assert ref.current_sha256(tmp_path) != ref.sha256
    p.unlink()
    assert ref.current_sha256(tmp_path) is None


# --- 2. the key covers the package's source, and only changes when it changes ----------------------


def _copy_source(tmp_path: Path) -> Path:
    src = tmp_path / "src"
    for pkg in ("bim_align", "tasks"):
        shutil.copytree(REPO / pkg, src / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    return src


def _in_copy(src: Path, code: str, *args: str) -> str:
    """Run ``code`` in a fresh interpreter that imports the package from the copy ``src``; its last line."""
    env = {**os.environ, "PYTHONPATH": str(src), "PREFECT_HOME": str(src.parent / "home")}
    check = f"import bim_align, sys; assert bim_align.__file__.startswith({str(src)!r}), bim_align.__file__\n"
    out = subprocess.run(
        [sys.executable, "-c", check + code, *args],
        env=env,
        cwd=src.parent,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


def test_source_edit_changes_the_code_version_which_is_stable_across_processes(tmp_path) -> None:
    """Row 3: the key hashed one module per stage and a constant version; now the whole source."""
    src = _copy_source(tmp_path)

    def version() -> str:
        return _in_copy(src, "from tasks.runtime import code_version; print(code_version())")

    first = version()
    assert version() == first  # another process, nothing changed: the same version
    with open(src / "bim_align" / "align" / "losses.py", "a") as f:
        f.write("\n# a changed loss\n")
    after_losses = version()
    with open(src / "bim_align" / "align" / "trainer.py", "a") as f:
        f.write("\n# a changed schedule\n")
    after_trainer = version()
    assert len({first, after_losses, after_trainer}) == 3
    (src / "bim_align" / "render" / "_kernels.c").write_text("/* another kernel */")
    after_kernels = version()
    assert after_kernels != after_trainer
    (src / "bim_align" / "align" / "__pycache__").mkdir(exist_ok=True)
    (src / "bim_align" / "align" / "__pycache__" / "x.pyc").write_bytes(b"compiled, not source")
    assert version() == after_kernels  # caches are not source


def _coarse_fine_keys(run_dir: Path, results: Path) -> dict[str, str]:
    from types import SimpleNamespace

    from bim_align.config import resolve_config
    from bim_align.run_folder import RunFolder
    from tasks import stages as T
    from tasks.runtime import stage_cache_key

    cfg = resolve_config("quick")
    run = RunFolder(run_dir)
    return {
        t.name: stage_cache_key(
            SimpleNamespace(task=t.with_options(result_storage=results)),
            {"cfg": c, "run": run, "device": "cpu"},
        )
        for t, c in ((T.coarse_task, cfg.coarse), (T.fine_task, cfg.fine))
    }


def test_coarse_and_fine_keys_follow_the_code_version(tmp_path, monkeypatch) -> None:
    from tasks import runtime

    monkeypatch.setattr(runtime, "code_version", lambda: "source A")
    a = _coarse_fine_keys(tmp_path / "run", tmp_path / "results")
    assert _coarse_fine_keys(tmp_path / "run", tmp_path / "results") == a
    monkeypatch.setattr(runtime, "code_version", lambda: "source B")
    b = _coarse_fine_keys(tmp_path / "run", tmp_path / "results")
    assert a["coarse-alignment"] != b["coarse-alignment"] and a["fine-alignment"] != b["fine-alignment"]


_KEYS = """
import json, sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from test_faults_cache import _coarse_fine_keys
from tasks.runtime import code_version
print(json.dumps({"code": code_version(), **_coarse_fine_keys(Path(sys.argv[2]), Path(sys.argv[3]))}))
"""


@pytest.mark.slow
def test_source_edit_invalidates_the_real_coarse_and_fine_keys_in_new_processes(tmp_path) -> None:
    """The same end to end: each key computed by the real key function in a fresh process (about 25 s)."""
    src = _copy_source(tmp_path)

    def keys() -> dict:
        return json.loads(
            _in_copy(src, _KEYS, str(Path(__file__).parent), str(tmp_path / "run"), str(tmp_path / "results"))
        )

    first = keys()
    assert keys() == first
    with open(src / "bim_align" / "align" / "losses.py", "a") as f:
        f.write("\n# a changed loss\n")
    edited = keys()
    assert edited["coarse-alignment"] != first["coarse-alignment"]
    assert edited["fine-alignment"] != first["fine-alignment"]
    assert keys() == edited


# --- 3. results are JSON; a planted result file is never loaded -----------------------------------


def _planted_records(marker: Path) -> dict[str, bytes]:
    """Result files whose loading by Prefect (as it was configured before: pickle) runs ``touch marker``."""
    import lzma

    import cloudpickle

    payload = cloudpickle.dumps(_Boom(marker))
    meta = {"storage_key": None, "expiration": None, "prefect_version": "3.9.8", "storage_block_id": None}

    def record(serializer: dict, result: bytes) -> bytes:
        return json.dumps(
            {"metadata": {**meta, "serializer": serializer}, "result": result.decode()}
        ).encode()

    return {
        # the record's own metadata picks the deserializer
        "pickle-record": record({"type": "pickle", "picklelib": "cloudpickle"}, base64.encodebytes(payload)),
        "compressed-pickle-record": record(
            {"type": "compressed/pickle", "compressionlib": "lzma"},
            base64.encodebytes(lzma.compress(base64.encodebytes(payload))),
        ),
        # not a record at all: Prefect falls back to the store's serializer (pickle by default)
        "bare-pickle": base64.encodebytes(payload),
    }


def test_planted_payloads_would_run_if_prefect_read_them(tmp_path) -> None:
    """The control for the next test: each planted file really is live when Prefect deserializes it."""
    from prefect._internal.result_records import ResultRecord
    from prefect.serializers import PickleSerializer

    for name in _planted_records(tmp_path / "m"):
        marker = tmp_path / f"ran-{name}"
        content = _planted_records(marker)[name]
        with contextlib.suppress(Exception):  # the payload runs before its (nonsense) result is checked
            ResultRecord.deserialize(content, backup_serializer=PickleSerializer())
        assert marker.exists(), name


@pytest.mark.usefixtures("prefect_harness")
def test_tampered_result_file_is_rejected_without_running_it(tmp_path, monkeypatch) -> None:
    """Row 7: a file replaced in OUT/.prefect/results ran as code (cloudpickle). Now results are JSON,
    and a file bim-align did not write is moved to quarantine unread: the stage is computed again."""
    import bim_align.io.images as images_mod
    from flows.survey import survey_flow
    from tasks.results import SERIALIZER_TYPE, ResultJSONSerializer

    calls = []
    real = images_mod.scan_survey
    monkeypatch.setattr(images_mod, "scan_survey", lambda *a, **k: calls.append(1) or real(*a, **k))
    photos, bim = _photos(tmp_path / "photos"), _box_obj(tmp_path / "bim.obj")
    out = tmp_path / "run"

    def run() -> dict:
        return survey_flow(
            images=str(photos),
            bim=[str(bim)],
            out=str(out),
            preset="quick",
            overrides={"bim": {"units": "m"}},
            stop_after="survey",
        )

    r1 = run()
    results = out / ".prefect" / "results"
    assert (
        stat.S_IMODE(results.stat().st_mode) == 0o700
        and stat.S_IMODE((out / ".prefect").stat().st_mode) == 0o700
    )
    record = next(results.glob("scan-survey-*"))
    doc = json.loads(record.read_bytes())
    assert doc["metadata"]["serializer"] == {"type": SERIALIZER_TYPE}  # JSON, not a pickle
    survey = ResultJSONSerializer().loads(doc["result"].encode())
    assert type(survey).__name__ == "SurveyArtifact" and survey.content_hash() == r1["artifacts"]["survey"]
    assert len(calls) == 1 and run()["stages"]["survey"]["status"] == "cached"

    planted = _planted_records(tmp_path / "marker")
    # our own format naming a type outside the package: passes the format check, refused on decoding
    planted["bim-align-json-naming-os-system"] = json.dumps(
        {
            "metadata": {"serializer": {"type": SERIALIZER_TYPE}},
            "result": json.dumps(
                {"__bim_align_model__": "os:system", "data": f"touch {tmp_path / 'marker'}"}
            ),
        }
    ).encode()
    for n, (name, content) in enumerate(planted.items(), start=1):
        record.write_bytes(content)
        r = run()
        assert not (tmp_path / "marker").exists(), f"{name}: the planted result ran"
        assert r["stages"]["survey"]["status"] == "ok" and len(calls) == 1 + n, name
        assert json.loads(record.read_bytes())["metadata"]["serializer"] == {"type": SERIALIZER_TYPE}
        if name.startswith("bim-align-json"):
            continue  # in the right format: overwritten by the recomputed result
        assert any(q.read_bytes() == content for q in (out / ".prefect" / "quarantine").iterdir()), name
    assert run()["stages"]["survey"]["status"] == "cached"


def test_result_serializer_builds_only_bim_align_types(tmp_path) -> None:
    from bim_align.artifacts import AlignmentArtifact, FileRef
    from bim_align.errors import InputError
    from tasks.results import ResultJSONSerializer, UntrustedResultError
    from tasks.runtime import DeterministicCrashError

    s = ResultJSONSerializer()
    art = AlignmentArtifact(run_dir=str(tmp_path), bim_to_sfm=np.eye(4).tolist(), scale=np.float64(2.0))
    art.files["alignment"] = FileRef(path="alignment.json", sha256="0" * 64, bytes=3, stamp=(3, 1, 2, 4))
    value = {
        "art": art,
        "n": np.int64(3),
        "where": tmp_path,
        "err": InputError("bad BIM"),
        "crash": DeterministicCrashError("twice"),
    }
    back = s.loads(s.dumps(value))
    assert back["art"] == art and back["n"] == 3 and back["where"] == tmp_path
    assert type(back["err"]) is InputError and str(back["err"]) == "bad BIM"
    assert type(back["crash"]) is DeterministicCrashError
    with pytest.raises(TypeError, match="never arrays"):
        s.dumps({"depth": np.zeros((2, 2))})

    assert "antigravity" not in sys.modules
    for hostile in (
        {"__bim_align_model__": "antigravity:Thing", "data": {}},
        {"__bim_align_model__": "os:system", "data": "touch x"},
        {"__bim_align_model__": "prefect.settings:Settings", "data": {}},
        {"__bim_align_model__": "bim_align.hashing:sha256_file", "data": "/etc/passwd"},
    ):
        with pytest.raises(UntrustedResultError):
            s.loads(json.dumps(hostile).encode())
    assert "antigravity" not in sys.modules  # nothing outside the package was imported
    foreign = s.loads(json.dumps({"__bim_align_error__": "antigravity:Boom", "message": "m"}).encode())
    assert type(foreign) is RuntimeError and "antigravity" not in sys.modules


# --- 4. retries that mean it ----------------------------------------------------------------------


def _crash_flow():
    from prefect import flow, task

    from tasks.stages import _COMMON, _call

    opts = {**_COMMON, "cache_key_fn": None, "persist_result": False, "retry_delay_seconds": 0.1}

    @task(name="crashy-stage", **opts)
    def crashy(attempts: list, marker: str, always: bool) -> str:
        attempts.append(1)
        if always:
            return _call("ctypes:string_at", 0, isolate=True, timeout_s=120)  # SIGSEGV in native code
        return _call("test_faults_cache:crash_unless_marker", marker, isolate=True, timeout_s=120)

    @flow(name="bim-align-crash-test", validate_parameters=False)
    def crash_flow(attempts: list, marker: str, always: bool) -> str:
        return crashy(attempts, marker, always)

    return crash_flow


@pytest.mark.usefixtures("prefect_harness")
def test_native_crash_is_retried_once_then_failed_as_deterministic(tmp_path) -> None:
    """Row 9: a COLMAP crash was retried twice as transient. Now: one retry, then
    DeterministicCrashError naming the stage, its input and the signal."""
    from tasks.runtime import DeterministicCrashError, WorkerLostError, is_transient

    crash_flow = _crash_flow()
    attempts: list = []
    with pytest.raises(DeterministicCrashError) as info:
        crash_flow(attempts, str(tmp_path / "unused"), always=True)
    assert len(attempts) == 2  # one retry, not two
    msg = str(info.value)
    assert "crashy-stage" in msg and "twice" in msg and "SIGSEGV" in msg and "0" in msg
    assert not is_transient(info.value) and isinstance(info.value.__cause__, WorkerLostError)
    assert info.value.__cause__.exit_code == -signal.SIGSEGV

    # a crash that does not repeat is transient: retried once and the stage succeeds
    attempts = []
    assert crash_flow(attempts, str(tmp_path / "crashed-once"), always=False) == "recovered"
    assert len(attempts) == 2


# --- 5. the compiled-kernel cache -----------------------------------------------------------------


_CONSTRUCTOR_C = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) { FILE *f = fopen("%s", "w"); if (f) fclose(f); }
"""


@pytest.fixture
def kernels(tmp_path, monkeypatch):
    from bim_align.render import cpu_kernels

    if shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.delenv("BIM_ALIGN_NO_CKERNELS", raising=False)
    monkeypatch.setattr(cpu_kernels, "_libs", {})
    return cpu_kernels


def test_kernel_cache_is_private_and_never_loads_a_planted_library(tmp_path, monkeypatch, kernels) -> None:
    """Row 12: the .so was loaded from a world-writable temp folder without a check."""
    import torch

    cache = tmp_path / "kernels"
    cache.mkdir(mode=0o777)
    os.chmod(cache, 0o777)
    monkeypatch.setenv("BIM_ALIGN_KERNEL_CACHE", str(cache))
    assert kernels.load(torch.float32) is not None
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    (meta_path,) = cache.glob("render_float_*.json")
    meta = json.loads(meta_path.read_text())
    so = cache / meta["so"]
    from bim_align.hashing import sha256_file

    assert meta["so_sha256"] == sha256_file(so) and meta["source_sha256"] == sha256_file(kernels._SRC)

    # plant a library whose load runs code, under the name the sidecar gives
    marker = tmp_path / "planted-ran"
    planted_c = tmp_path / "planted.c"
    planted_c.write_text(_CONSTRUCTOR_C % marker)
    subprocess.run(["cc", "-shared", "-fPIC", "-o", str(so), str(planted_c)], check=True)
    monkeypatch.setattr(kernels, "_libs", {})
    lib = kernels.load(torch.float32)
    assert not marker.exists(), "a planted kernel library was loaded"
    assert lib is not None and hasattr(lib, "raster_fwd")  # rebuilt from the source
    assert (
        sha256_file(cache / json.loads(meta_path.read_text())["so"])
        == json.loads(meta_path.read_text())["so_sha256"]
    )


def test_kernel_cache_avoids_a_folder_others_can_write(tmp_path, monkeypatch, kernels) -> None:
    from bim_align.private_folder import UnsafeFolderError, private_folder

    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)  # writable by everyone, no sticky bit: the cache could be swapped
    monkeypatch.setenv("BIM_ALIGN_KERNEL_CACHE", str(shared / "kernels"))
    with pytest.raises(UnsafeFolderError, match="other users"):
        private_folder(shared / "kernels", check_parent=True)
    chosen = kernels._cache_dir()
    assert chosen != shared / "kernels" and stat.S_IMODE(chosen.stat().st_mode) == 0o700
    assert chosen.stat().st_uid == os.geteuid()
    if os.geteuid() == 0:  # a folder of another user is refused too
        theirs = tmp_path / "theirs"
        theirs.mkdir(mode=0o700)
        os.chown(theirs, 65534, 65534)
        with pytest.raises(UnsafeFolderError, match="belongs to user id 65534"):
            private_folder(theirs)


# --- 6. the ephemeral Prefect server dies with its parent -----------------------------------------


_PARENT = r"""
import subprocess, sys, time
from tasks.runtime import parent_bound_command
child = subprocess.Popen(parent_bound_command("http.server", "0", "--bind", "127.0.0.1"),
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
print(child.pid, flush=True)
time.sleep(300)
"""


def test_parent_bound_process_dies_with_a_killed_parent(tmp_path) -> None:
    parent = subprocess.Popen([sys.executable, "-c", _PARENT], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        assert _wait_for(lambda: _alive(child), 10)
        time.sleep(1.0)
        assert _alive(child)  # it runs while its parent lives
        parent.kill()
        parent.wait(10)
        assert _wait_for(lambda: not _alive(child), 10), "the child outlived its SIGKILLed parent"
    finally:
        parent.kill()


def test_prefect_uses_the_parent_bound_server(monkeypatch) -> None:
    from prefect.server.api.server import SubprocessASGIServer

    from tasks.local_api import ParentBoundASGIServer, bind_ephemeral_api_to_parent
    from tasks.runtime import PARENT_WATCH

    monkeypatch.setattr(SubprocessASGIServer, "_instances", {})
    assert bind_ephemeral_api_to_parent() and bind_ephemeral_api_to_parent()
    server = SubprocessASGIServer()  # what Prefect's client, events and logs workers ask for
    assert type(server) is ParentBoundASGIServer and not server.running

    started = []
    monkeypatch.setattr("subprocess.Popen", lambda cmd, env: started.append(cmd) or "proc")
    server.port = 8765
    assert server._run_uvicorn_command() == "proc"
    cmd = started[0]
    assert cmd[1:4] == ["-c", PARENT_WATCH, str(os.getpid())] and cmd[4] == "uvicorn"
    assert "prefect.server.api.server:create_app" in cmd and cmd[cmd.index("--port") + 1] == "8765"


_FLOW_THEN_HANG = r"""
import os, sys, time
os.environ["PREFECT_HOME"] = sys.argv[1]
os.environ["PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS"] = "240"
from flows.survey import use_local_prefect_home
from prefect import flow
from prefect.server.api.server import SubprocessASGIServer
use_local_prefect_home(sys.argv[1])
@flow
def hello() -> int:
    return 1
hello()
print(SubprocessASGIServer._instances[None].server_process.pid, flush=True)
time.sleep(300)
"""


@pytest.mark.slow
def test_ephemeral_prefect_server_dies_with_a_killed_flow(tmp_path) -> None:
    """Row 12: ``kill -9`` of a run orphaned Prefect's ephemeral API server (about 40 s here)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME")}
    proc = subprocess.Popen(
        [sys.executable, "-c", _FLOW_THEN_HANG, str(tmp_path / "home")],
        cwd=REPO,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        server = int(proc.stdout.readline())
        assert _alive(server)
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
        assert _wait_for(lambda: not _alive(server), 15), "the ephemeral API server outlived its run"
    finally:
        proc.kill()
