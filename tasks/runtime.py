"""Plumbing shared by the stage tasks: cache keys, the retry rule, result storage, process isolation.

Nothing here does maths. The rules:

* Cache keys are content hashes: an artifact's ``content_hash()``, a file's (or folder's) sha256, a
  config's JSON, plus the code version (``bim_align.__version__``, the task's source and the
  source of the library module that does the work) and the run folder the outputs live in.
* Transient failures (``OSError``, a lost worker process) are retried with backoff; deterministic
  ones (``InputError``, ``StageError``, a stage timeout) are not: retrying cannot help.
* Heavy native stages run in a ``spawn`` subprocess that is killed on timeout, because Prefect's
  thread-based timeouts cannot interrupt native code (Prefect issue 15760).
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import json
import multiprocessing as mp
import os
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

import bim_align
from bim_align.artifacts import Artifact
from bim_align.errors import InputError, StageError
from bim_align.hashing import sha256_file, sha256_tree
from bim_align.run_folder import RunFolder

ProgressFn = Callable[[int, int, dict[str, Any]], None]


class StageTimeoutError(StageError):
    """A stage ran past its time limit and its process was killed."""


class WorkerLostError(RuntimeError):
    """The process running a stage died without a result (killed, out of memory, crashed)."""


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
            return "file:" + sha256_file(value)
        if value.is_dir():
            return "tree:" + sha256_tree(value)
        return "missing:" + str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(fingerprint(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}={fingerprint(v)}" for k, v in sorted(value.items(), key=lambda kv: str(kv[0]))) + "}"
    if value is None or isinstance(value, (str, int, float, bool)):
        return json.dumps(value)
    token = getattr(value, "cache_token", None)
    if callable(token):
        token = token()
    if token is not None:
        return f"obj:{type(value).__qualname__}:{token}"
    # An object without a declared identity (e.g. a segmenter) is keyed by its type and public state.
    state = {k: v for k, v in sorted(vars(value).items()) if not k.startswith("_")} if hasattr(value, "__dict__") else {}
    return f"obj:{type(value).__module__}.{type(value).__qualname__}:" + fingerprint({k: str(v) for k, v in state.items()})


def _module_source_hash(target: str) -> str:
    module_name = target.split(":", 1)[0]
    try:
        src = inspect.getsource(importlib.import_module(module_name))
    except (OSError, TypeError, ImportError):
        src = module_name
    return hashlib.sha256(src.encode()).hexdigest()


# task name -> "module:function" of the library code it calls (its source is part of the key)
STAGE_TARGETS: dict[str, str] = {}
# parameters that do not change a stage's result (progress sinks, timeouts, isolation)
NOT_KEYED = {"progress", "timeout_s", "isolate", "artifact_key"}


def stage_cache_key(context: Any, parameters: dict[str, Any]) -> str:
    """Prefect ``cache_key_fn``: inputs' content + code version + the run folder."""
    task = context.task
    h = hashlib.sha256()
    h.update(bim_align.__version__.encode())
    try:
        h.update(inspect.getsource(task.fn).encode())
    except (OSError, TypeError):
        h.update(task.name.encode())
    target = STAGE_TARGETS.get(task.name)
    if target:
        h.update(_module_source_hash(target).encode())
    for name in sorted(parameters):
        if name in NOT_KEYED:
            continue
        h.update(name.encode())
        h.update(fingerprint(parameters[name]).encode())
    return f"{task.name}-{h.hexdigest()[:32]}"


def files_present(art: Any) -> bool:
    """True when every file an artifact names still exists (a cached artifact is stale otherwise)."""
    if not isinstance(art, Artifact):
        return True
    return all(art.path(k).exists() for k in art.files)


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


def _child(target: str, args: tuple, kwargs: dict, conn: Any, with_progress: bool, parent_pid: int = 0) -> None:
    if parent_pid:
        _exit_with_parent(parent_pid)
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


def run_isolated(target: str, *args: Any, timeout_s: float | None = None, progress: ProgressFn | None = None,
                 **kwargs: Any) -> Any:
    """Run ``module:function(*args, **kwargs)`` in a fresh 'spawn' process; kill it after ``timeout_s``.

    Arguments and the result travel pickled (artifacts and configs are small pydantic models).
    ``progress`` (step, total, info) calls made in the child are forwarded to the parent's callable.
    Raises ``StageTimeoutError`` on timeout, ``WorkerLostError`` when the child dies without a
    result, and re-raises the child's own exception otherwise.
    """
    ctx = mp.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(target, args, kwargs, send, progress is not None, os.getpid()), daemon=True,
                       name=f"bim-align:{target}")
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
                    raise WorkerLostError(f"stage process for {target} died (exit code {proc.exitcode})") from None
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
                    "raise the stage timeout or use a smaller preset")
            if not proc.is_alive() and not recv.poll(0):
                raise WorkerLostError(f"stage process for {target} died (exit code {proc.exitcode})")
    finally:
        _stop(proc)
        recv.close()
