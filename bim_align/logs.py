"""Where a run's log lines go: every line into ``OUT/log.txt``, only stage progress on the console.

Two kinds of output reach a terminal during a run: Python logging (ours, Prefect's, the libraries')
and what native code writes straight to file descriptors 1 and 2 (COLMAP's glog, OpenMP, open3d).
``RunLogHandler`` collects the first into the run's ``log.txt``; ``redirect_native_output``, called
first thing in a stage subprocess, sends the second there too. The subprocess learns the file from
``LOG_FILE_ENV``, which the command sets and spawned processes inherit.

``log.txt`` is created only once the folder holds ``run.json``: until then the folder may still be
refused as ``--out`` (a new file in it would make it look foreign), so earlier lines are held in
memory and written when the run has claimed it.
"""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

LOG_NAME = "log.txt"
LOG_FILE_ENV = "BIM_ALIGN_LOG_FILE"
_FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"
_MAX_HELD = 20_000
"""Lines kept in memory before the run folder is claimed (the oldest are dropped beyond this)."""
_QUIET = (
    "bim_align",
    "trimesh",
    "PIL",
    "matplotlib",
    "numba",
    "urllib3",
    "httpx",
    "httpcore",
    "asyncio",
    "aiosqlite",
    "alembic",
    "docket",
    "uvicorn",
    "fakeredis",
    "websockets",
    "prefect.task_runs",
)
"""Loggers whose lines below WARNING go to log.txt only, never to the console (the stage display,
``bim_align.console``, says what each task run did in one line)."""
_CHATTY = ("httpx", "httpcore", "aiosqlite")
"""Loggers kept at WARNING while a run logs (Prefect's client logs every API request at INFO)."""


class RunLogHandler(logging.Handler):
    """Appends every record to ``run_dir/log.txt``, holding records until ``run_dir/run.json`` exists."""

    def __init__(self, run_dir: str | Path, level: int = logging.DEBUG) -> None:
        super().__init__(level)
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOG_NAME
        self._held: list[str] = []
        self._file: TextIO | None = None
        self.setFormatter(logging.Formatter(_FORMAT))

    def _open(self) -> TextIO | None:
        if self._file is None and (self.run_dir / "run.json").is_file():
            self._file = open(self.path, "a", encoding="utf-8", errors="replace")  # noqa: SIM115 - kept open
            for line in self._held:
                self._file.write(line)
            self._held.clear()
        return self._file

    def emit(self, record: logging.LogRecord) -> None:
        try:
            line = self.format(record) + "\n"
            self.acquire()
            try:
                f = self._open()
                if f is None:
                    self._held.append(line)
                    del self._held[:-_MAX_HELD]
                else:
                    f.write(line)
                    f.flush()
            finally:
                self.release()
        except Exception:  # noqa: BLE001 - logging must never break the run
            self.handleError(record)

    def close(self) -> None:
        self.acquire()
        try:
            self._open()  # the run may have claimed the folder after the last record
            if self._file is not None:
                self._file.close()
                self._file = None
            self._held.clear()
        finally:
            self.release()
            super().close()


class _ConsoleFilter(logging.Filter):
    """The console gets INFO and above, without the libraries' chatter (``_QUIET``) below WARNING and
    without tracebacks."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info or record.exc_text:
            # the traceback is in log.txt already (its handler runs first); the console keeps the message
            record.exc_info, record.exc_text = None, None
        if record.levelno >= logging.WARNING:
            return True
        quiet = any(record.name == n or record.name.startswith(n + ".") for n in _QUIET)
        return record.levelno >= logging.INFO and not quiet


@contextmanager
def run_logging(run_dir: str | Path) -> Iterator[RunLogHandler]:
    """For the length of a command: every log record and warning into ``run_dir/log.txt``.

    Attaches to the root logger (and to any of Prefect's loggers that does not propagate), captures
    ``warnings``, and exports ``LOG_FILE_ENV`` so stage subprocesses send their native output to the
    same file (``redirect_native_output``). Console handlers already installed keep INFO and above,
    minus the libraries' INFO chatter."""
    handler = RunLogHandler(Path(run_dir).expanduser().resolve())
    targets = [logging.getLogger()] + [
        logging.getLogger(n) for n in ("prefect", "prefect.flow_runs", "prefect.task_runs")
    ]
    root = logging.getLogger()
    old_root_level = root.level
    root.setLevel(min(root.level or logging.INFO, logging.INFO))  # INFO reaches log.txt; DEBUG only if asked
    console_filter = _ConsoleFilter()
    consoles = [
        h
        for t in targets
        for h in t.handlers
        if isinstance(h, logging.StreamHandler) and getattr(h, "stream", None) in (sys.stderr, sys.stdout)
    ]
    for h in consoles:
        h.addFilter(console_filter)
    attached = []
    for t in targets:
        if handler not in t.handlers and (t is root or not t.propagate):
            t.handlers.insert(0, handler)  # before the console's filter drops the traceback
            attached.append(t)
    chatty = {n: logging.getLogger(n).level for n in _CHATTY}
    for n in _CHATTY:  # one line per API request would bury the run's own lines
        logging.getLogger(n).setLevel(logging.WARNING)
    old_env = os.environ.get(LOG_FILE_ENV)
    os.environ[LOG_FILE_ENV] = str(handler.path)
    logging.captureWarnings(True)
    try:
        yield handler
    finally:
        logging.captureWarnings(False)
        if old_env is None:
            os.environ.pop(LOG_FILE_ENV, None)
        else:
            os.environ[LOG_FILE_ENV] = old_env
        for t in attached:
            t.removeHandler(handler)
        for h in consoles:
            h.removeFilter(console_filter)
        for n, level in chatty.items():
            logging.getLogger(n).setLevel(level)
        root.setLevel(old_root_level)
        handler.close()


def redirect_native_output(path: str | Path | None = None) -> Path | None:
    """In a stage subprocess: point file descriptors 1 and 2 (and ``sys.stdout``/``stderr``) at the log.

    ``path`` defaults to ``$BIM_ALIGN_LOG_FILE``; with neither, nothing changes (tests, the library
    used directly). COLMAP writes through glog and ``std::cout`` to the descriptors themselves, which
    is why Python-level redirection alone is not enough. Returns the file used, or None."""
    target = path or os.environ.get(LOG_FILE_ENV)
    if not target:
        return None
    p = Path(target)
    if not p.parent.is_dir():
        return None
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    except OSError:  # an unwritable log must not fail the stage: its output stays on the console
        return None
    try:
        for std in (1, 2):
            os.dup2(fd, std)
    finally:
        os.close(fd)
    sys.stdout = open(1, "w", encoding="utf-8", errors="replace", buffering=1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", encoding="utf-8", errors="replace", buffering=1, closefd=False)  # noqa: SIM115
    logging.basicConfig(level=logging.INFO, format=_FORMAT, stream=sys.stderr, force=True)
    warnings.simplefilter("default")
    return p


__all__ = ["LOG_FILE_ENV", "LOG_NAME", "RunLogHandler", "redirect_native_output", "run_logging"]
