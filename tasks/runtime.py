"""Plumbing shared by the stage tasks: cache keys, output checks, the retry rule, process isolation.

Nothing here does maths. The rules:

* Cache keys are content hashes: an artifact's ``content_hash()``, a file's (or folder's) sha256, a
  config's JSON, plus the code (``code_version()``: the source of every module of ``bim_align`` and
  ``tasks``, the compiled kernels' C source, Python and the native libraries' versions) and the run
  folder the outputs live in.
* A cached result is used only while the files it names still hold what it recorded
  (``stale_outputs``); the ledger in ``<run>/.prefect/outputs.json`` tells a file that a later stage
  rewrote on purpose (``alignment.json``) from one that an earlier run with other inputs left.
* Transient failures (``OSError``, a lost worker process) are retried with backoff; deterministic
  ones (``InputError``, ``StageError``, a stage timeout) are not: retrying cannot help. A stage
  process that dies twice on the same input is a deterministic native crash
  (``DeterministicCrashError``): one retry, then the stage fails naming its input.
* Heavy native stages run in a ``spawn`` subprocess that is killed on timeout, because Prefect's
  thread-based timeouts cannot interrupt native code (Prefect issue 15760).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import json
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel

import bim_align
import tasks
from bim_align.artifacts import Artifact, BimArtifact, SurveyArtifact
from bim_align.errors import InputError, StageError
from bim_align.hashing import file_stamp, sha256_sources, sha256_stamped, sha256_tree
from bim_align.run_folder import RunFolder, package_versions, write_json_atomic

ProgressFn = Callable[[int, int, dict[str, Any]], None]


class StageTimeoutError(StageError):
    """A stage ran past its time limit and its process was killed."""


class WorkerLostError(RuntimeError):
    """The process running a stage died without a result (killed, out of memory, crashed).

    ``exit_code`` is the process's exit status, negative for the signal that killed it.
    """

    def __init__(self, message: str, exit_code: int | None = None, target: str = ""):
        super().__init__(message)
        self.exit_code = exit_code
        self.target = target

    def __reduce__(self) -> tuple[Any, ...]:  # keep the fields when pickled (results, processes)
        return (type(self), (str(self), self.exit_code, self.target))


class DeterministicCrashError(StageError):
    """A stage's process died twice on the same input (a native crash, not a hiccup): not retried.

    A service should not retry the survey on later nights until its input changes.
    """


def exit_description(exit_code: int | None) -> str:
    """'exit code 7' or 'killed by signal SIGSEGV (-11)'."""
    if exit_code is not None and exit_code < 0:
        try:
            name = signal.Signals(-exit_code).name
        except ValueError:
            name = f"signal {-exit_code}"
        return f"killed by {name} (exit code {exit_code})"
    return f"exit code {exit_code}"


# Failures worth another try: I/O hiccups (network shares, object stores) and a lost worker.
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (OSError, ConnectionError, WorkerLostError)
# Failures that will happen again with the same input.
DETERMINISTIC_ERRORS: tuple[type[BaseException], ...] = (InputError, StageError, ValueError, TypeError)


def is_transient(exc: BaseException | None) -> bool:
    """True when retrying ``exc`` can help."""
    if exc is None or isinstance(exc, DETERMINISTIC_ERRORS):
        return False
    return isinstance(exc, TRANSIENT_ERRORS)


def retry_on_transient(task: Any, task_run: Any, state: Any) -> bool:
    """Prefect ``retry_condition_fn``: retry only transient failures."""
    try:
        exc = state.result(raise_on_failure=False)
    except BaseException as e:  # the state may re-raise instead of returning the exception  # noqa: BLE001
        exc = e
    return is_transient(exc if isinstance(exc, BaseException) else None)


# task run -> how many times its stage process died; a second death is not transient.
_CRASHES: dict[str, int] = {}
_CRASHES_LOCK = threading.Lock()


def crash_outcome(run_key: str, stage: str, exc: WorkerLostError, inputs: str) -> BaseException:
    """What a lost stage process means: ``exc`` itself (transient, retried once) the first time for
    ``run_key`` (one task run), a ``DeterministicCrashError`` naming the stage and its input the second."""
    with _CRASHES_LOCK:
        _CRASHES[run_key] = n = _CRASHES.get(run_key, 0) + 1
    if n < 2:
        return exc
    return DeterministicCrashError(
        f"stage {stage} crashed twice on the same input ({exit_description(exc.exit_code)}): {inputs}. "
        "This is not transient and is not retried; fix or replace that input (or the stage's config) "
        "and run again"
    )


def describe_input(value: Any) -> str:
    """A short human name for one stage input (for error messages)."""
    if isinstance(value, SurveyArtifact):
        return f"the survey {value.image_dir} ({len(value.images)} images)"
    if isinstance(value, BimArtifact):
        return "the BIM " + ", ".join(value.sources)
    if isinstance(value, Artifact):
        return f"{type(value).__name__} {value.content_hash()[:12]}"
    if isinstance(value, RunFolder):
        return ""
    if isinstance(value, BaseModel):
        return f"{type(value).__name__} {hashlib.sha256(value.model_dump_json().encode()).hexdigest()[:12]}"
    if isinstance(value, (list, tuple)):
        return ", ".join(d for d in (describe_input(v) for v in value) if d)
    return repr(value) if not isinstance(value, Path) else str(value)


def describe_inputs(args: Sequence[Any], kwargs: dict[str, Any]) -> str:
    parts = [describe_input(v) for v in (*args, *kwargs.values()) if not callable(v)]
    return "; ".join(p for p in parts if p) or "(no inputs)"


def retry_delays() -> list[float]:
    """Backoff between retries, in seconds (``BIM_ALIGN_RETRY_BASE_S`` scales it; tests use a tiny one)."""
    base = float(os.environ.get("BIM_ALIGN_RETRY_BASE_S", "10"))
    return [base, base * 4]


# --- cache keys -----------------------------------------------------------------------------------


def fingerprint(value: Any) -> str:
    """A stable string standing for ``value``'s content."""
    if isinstance(value, Artifact):
        return "artifact:" + value.content_hash()
    if isinstance(value, BaseModel):
        return "model:" + type(value).__name__ + ":" + value.model_dump_json()
    if isinstance(value, RunFolder):
        # Outputs live in the run folder, so a cached result is only valid for the same folder.
        return "run:" + str(value.root)
    if isinstance(value, Path):
        if value.is_file():
            return "file:" + sha256_stamped(value)[0]
        if value.is_dir():
            return "tree:" + sha256_tree(value)
        return "missing:" + str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(fingerprint(v) for v in value) + "]"
    if isinstance(value, dict):
        return (
            "{"
            + ",".join(f"{k}={fingerprint(v)}" for k, v in sorted(value.items(), key=lambda kv: str(kv[0])))
            + "}"
        )
    if value is None or isinstance(value, (str, int, float, bool)):
        return json.dumps(value)
    token = getattr(value, "cache_token", None)
    if callable(token):
        token = token()
    if token is not None:
        return f"obj:{type(value).__qualname__}:{token}"
    # An object without a declared identity (e.g. a segmenter) is keyed by its type and public state.
    state = (
        {k: v for k, v in sorted(vars(value).items()) if not k.startswith("_")}
        if hasattr(value, "__dict__")
        else {}
    )
    return f"obj:{type(value).__module__}.{type(value).__qualname__}:" + fingerprint(
        {k: str(v) for k, v in state.items()}
    )


# Native libraries whose versions change stage results (their version is part of every key).
_KEYED_PACKAGES = (
    "numpy",
    "scipy",
    "torch",
    "pycolmap",
    "open3d",
    "open3d-cpu",
    "trimesh",
    "opencv-python-headless",
    "ifcopenshell",
    "onnxruntime",
    "gsplat",
    "pydantic",
)


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """Hash of the code every stage runs: all source of ``bim_align`` (with ``_kernels.c``) and ``tasks``,
    and the Python and library versions. Computed once per process; the same in every process while
    nothing changed, and different after any source edit (a stage's imports are not traced: any
    edit of the package invalidates every stage, which is the safe side)."""
    roots = [Path(bim_align.__file__).parent, Path(tasks.__file__).parent]
    versions = {k: v for k, v in package_versions().items() if k == "python" or k in _KEYED_PACKAGES}
    h = hashlib.sha256(sha256_sources(roots).encode())
    h.update(json.dumps(versions, sort_keys=True).encode())
    return h.hexdigest()


# parameters that do not change a stage's result (progress sinks, timeouts, isolation)
NOT_KEYED = {"progress", "timeout_s", "isolate", "artifact_key"}


def stage_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    """Prefect ``cache_key_fn``: the task, its inputs' content, the code version and the run folder."""
    task = context.task
    h = hashlib.sha256()
    h.update(task.name.encode())
    h.update(code_version().encode())
    for name in sorted(parameters):
        if name in NOT_KEYED:
            continue
        h.update(name.encode())
        h.update(fingerprint(parameters[name]).encode())
    from tasks.results import trusted_key  # Prefect is imported lazily: stage subprocesses do not need it

    # Prefect reads the record under this key next, from the task run's result store: a file there
    # that bim-align did not write is moved aside first.
    store = getattr(context, "result_store", None)
    storage = getattr(store, "result_storage", None) or getattr(task, "result_storage", None)
    return trusted_key(storage, f"{task.name}-{h.hexdigest()[:32]}")


# --- outputs of cached results --------------------------------------------------------------------

LEDGER_NAME = "outputs.json"


def _ledger_path(art: Artifact) -> Path:
    return Path(art.run_dir) / ".prefect" / LEDGER_NAME


def _read_ledger(path: Path) -> dict[str, dict[str, Any]]:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}  # no ledger (or a broken one): every changed file counts as stale, the safe side
    return data if isinstance(data, dict) else {}


def _current(path: Path, hints: Sequence[tuple[Any, Any]]) -> tuple[str | None, Any]:
    """(sha256, stamp) of ``path`` now, (None, None) when missing; a hint (stamp, sha) whose stamp
    still matches is trusted instead of re-hashing."""
    now = file_stamp(path)
    if now is None:
        return None, None
    for stamp, sha in hints:
        if stamp is not None and tuple(stamp) == now:
            return sha, now
    return sha256_stamped(path)


def _later(writer: str, stage: str, order: Sequence[str]) -> bool:
    return writer in order and stage in order and order.index(writer) > order.index(stage)


def stale_outputs(stage: str, art: Any, order: Sequence[str]) -> dict[str, str]:
    """Files a cached ``art`` names that no longer hold what it recorded: key -> 'missing' / 'changed'.

    A file rewritten by a stage later in ``order`` (as the ledger records) is not stale: stages
    hand their results on in the artifact, and a shared output (``alignment.json``) is meant to
    show the last stage's. A file rewritten by this stage or an earlier one (a run with other
    inputs) is.
    """
    if not isinstance(art, Artifact):
        return {}
    ledger = _read_ledger(_ledger_path(art))
    out: dict[str, str] = {}
    for key, ref in art.files.items():
        path = ref.resolve(art.run_dir)
        entry = ledger.get(str(path.resolve()), {})
        now, _ = _current(path, [(ref.stamp, ref.sha256), (entry.get("stamp"), entry.get("sha256"))])
        if now == ref.sha256:
            continue
        if now is not None and entry.get("sha256") == now and _later(str(entry.get("stage")), stage, order):
            continue
        out[key] = "missing" if now is None else "changed"
    return out


def record_outputs(stage: str, art: Any, order: Sequence[str]) -> None:
    """Note in the ledger that ``stage`` wrote the files ``art`` names (those that hold its content now)."""
    if not isinstance(art, Artifact) or not art.files:
        return
    path = _ledger_path(art)
    ledger = _read_ledger(path)
    for ref in art.files.values():
        p = ref.resolve(art.run_dir)
        key = str(p.resolve())
        entry = ledger.get(key, {})
        now, stamp = _current(p, [(ref.stamp, ref.sha256), (entry.get("stamp"), entry.get("sha256"))])
        if now == ref.sha256:  # else a later stage's content is there: its entry stays
            ledger[key] = {"sha256": now, "stamp": list(stamp) if stamp else None, "stage": stage}
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    write_json_atomic(path, ledger)


# --- process isolation ----------------------------------------------------------------------------


def _resolve(target: str) -> Callable[..., Any]:
    module_name, _, attr = target.partition(":")
    fn: Any = importlib.import_module(module_name)
    for part in attr.split("."):
        fn = getattr(fn, part)
    return fn


def _exit_with_parent(parent_pid: int, poll_s: float = 2.0) -> None:
    """In the stage process: exit when the parent (the task's worker) is gone, so a killed worker
    does not leave an orphaned stage burning CPU."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(poll_s)
            if os.getppid() != parent_pid:
                os._exit(70)

    threading.Thread(target=watch, name="bim-align-parent-watch", daemon=True).start()


# Runs as a helper process (the ephemeral Prefect API): exit when the parent is gone (getppid changes on reparenting), then
# hand the rest of argv to the named module as if it were run with ``python -m``. A poll rather than
# prctl(PR_SET_PDEATHSIG), which fires when the *thread* that started the child ends.
PARENT_WATCH = """\
import os, runpy, sys, threading, time
parent = int(sys.argv[1])
def watch():
    while True:
        if os.getppid() != parent:
            os._exit(0)
        time.sleep(0.5)
threading.Thread(target=watch, name="parent-watch", daemon=True).start()
if os.getppid() != parent:
    os._exit(0)
module = sys.argv[2]
sys.argv = [module] + sys.argv[3:]
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def parent_bound_command(module: str, *args: str) -> list[str]:
    """``python -m module args...`` that exits when this process dies."""
    return [sys.executable, "-c", PARENT_WATCH, str(os.getpid()), module, *args]


def _child(
    target: str, args: tuple, kwargs: dict, conn: Any, with_progress: bool, parent_pid: int = 0
) -> None:
    if parent_pid:
        _exit_with_parent(parent_pid)
    from bim_align.logs import redirect_native_output

    redirect_native_output()  # glog/COLMAP and other native output into the run's log.txt, off the console
    try:
        if with_progress:

            def progress(step: int, total: int, info: dict[str, Any] | None = None) -> None:
                conn.send(("progress", (int(step), int(total), dict(info or {}))))

            kwargs = {**kwargs, "progress": progress}
        result = _resolve(target)(*args, **kwargs)
        conn.send(("ok", result))
    except BaseException as e:  # report everything; the parent decides what it means  # noqa: BLE001
        tb = traceback.format_exc()
        try:
            conn.send(("error", (e, tb)))
        except Exception:  # the exception itself does not pickle  # noqa: BLE001
            conn.send(("error", (RuntimeError(f"{type(e).__name__}: {e}"), tb)))
    finally:
        conn.close()


def _stop(proc: Any) -> None:
    if proc.is_alive():
        proc.terminate()
        proc.join(3)
    if proc.is_alive():
        proc.kill()
        proc.join(3)


def run_isolated(
    target: str, *args: Any, timeout_s: float | None = None, progress: ProgressFn | None = None, **kwargs: Any
) -> Any:
    """Run ``module:function(*args, **kwargs)`` in a fresh 'spawn' process; kill it after ``timeout_s``.

    Arguments and the result travel pickled (artifacts and configs are small pydantic models).
    ``progress`` (step, total, info) calls made in the child are forwarded to the parent's callable.
    Raises ``StageTimeoutError`` on timeout, ``WorkerLostError`` when the child dies without a
    result, and re-raises the child's own exception otherwise.
    """
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(
        target=_child,
        args=(target, args, kwargs, send, progress is not None, os.getpid()),
        daemon=True,
        name=f"bim-align:{target}",
    )
    proc.start()
    send.close()
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    try:
        while True:
            wait = 0.5 if deadline is None else max(0.0, min(0.5, deadline - time.monotonic()))
            if recv.poll(wait):
                try:
                    kind, payload = recv.recv()
                except EOFError:
                    proc.join(5)
                    raise WorkerLostError(
                        f"stage process for {target} died ({exit_description(proc.exitcode)})",
                        proc.exitcode,
                        target,
                    ) from None
                if kind == "progress":
                    if progress is not None:
                        progress(*payload)
                    continue
                proc.join(10)
                if kind == "ok":
                    return payload
                exc, tb = payload
                if isinstance(exc, BaseException):
                    exc.add_note(f"in stage process for {target}:\n{tb}")
                    raise exc
                raise RuntimeError(str(payload))
            if deadline is not None and time.monotonic() >= deadline:
                raise StageTimeoutError(
                    f"stage {target} ran past its {timeout_s:.0f} s limit and was stopped; "
                    "raise the stage timeout or use a smaller preset"
                )
            if not proc.is_alive() and not recv.poll(0):
                raise WorkerLostError(
                    f"stage process for {target} died ({exit_description(proc.exitcode)})",
                    proc.exitcode,
                    target,
                )
    finally:
        _stop(proc)
        recv.close()
