"""Claims: one live run per run folder (``.claimed`` under an ``flock``, kept alive by a heartbeat process)."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bim_align.run_folder import write_json_atomic
from bim_align.sites.registry import CLAIM_LOCK, CLAIM_MARKER, IDENTITY_MARKER, is_processed


@contextlib.contextmanager
def _claim_lock(run_dir: Path) -> Iterator[None]:
    """Serialise claim decisions on one run folder across processes (released when the holder dies)."""
    fd = os.open(run_dir / CLAIM_LOCK, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing drops the flock


def _read_claim(marker: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(marker.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def claim_is_stale(run_dir: str | Path, stale_s: float, now: float | None = None) -> bool | None:
    """None when the folder is not claimed; else whether its claim was left by a dead run: its heartbeat
    (the claim file's mtime) is older than ``stale_s``, or the run outlived its recorded deadline."""
    marker = Path(run_dir) / CLAIM_MARKER
    info = _read_claim(marker)
    if info is None:
        return None
    now = time.time() if now is None else now
    try:
        beat = marker.stat().st_mtime
    except FileNotFoundError:
        return None
    deadline = info.get("deadline")
    return now - beat > stale_s or (isinstance(deadline, (int, float)) and now > deadline)


# The heartbeat is a separate tiny process, not a thread: native calls that hold the GIL (open3d's
# DBSCAN in-process held it for its whole 0.6 s run on 200k points; minutes on a real site) would
# silence a thread and let another worker take a live run's survey. It stops when its parent dies
# (it is re-parented) or the claim is no longer ours.
_HEARTBEAT = r"""
import json, os, sys, time
path, token, every, parent = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
while os.getppid() == parent:
    try:
        with open(path) as f:
            mine = json.load(f).get("token") == token
    except (OSError, ValueError):
        mine = False
    if not mine:
        sys.exit(3)
    try:
        os.utime(path)
    except OSError:
        pass
    end = time.monotonic() + every
    while os.getppid() == parent and time.monotonic() < end:
        time.sleep(min(0.5, every))
"""


class Claim:
    """A run's hold on one run folder: its token, the heartbeat that keeps it fresh, and release."""

    def __init__(self, run_dir: Path, token: str, owner: str):
        self.run_dir, self.token, self.owner = run_dir, token, owner
        self._beat: subprocess.Popen[bytes] | None = None

    @property
    def marker(self) -> Path:
        return self.run_dir / CLAIM_MARKER

    def owned(self) -> bool:
        """The claim file still carries this run's token (nobody took it over)."""
        info = _read_claim(self.marker)
        return bool(info) and info.get("token") == self.token

    def start_heartbeat(self, every_s: float) -> None:
        """Refresh the claim every ``every_s`` seconds from a helper process until ``stop_heartbeat``."""
        if self._beat is None:
            self._beat = subprocess.Popen(
                [
                    sys.executable,
                    "-I",
                    "-c",
                    _HEARTBEAT,
                    str(self.marker),
                    self.token,
                    str(every_s),
                    str(os.getpid()),
                ],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )

    def heartbeat_alive(self) -> bool:
        return self._beat is not None and self._beat.poll() is None

    def stop_heartbeat(self) -> None:
        if self._beat is not None:
            if self._beat.poll() is None:
                self._beat.terminate()
            try:
                self._beat.wait(5)
            except subprocess.TimeoutExpired:
                self._beat.kill()
                self._beat.wait()
            self._beat = None

    def release(self) -> None:
        """Stop the heartbeat and drop the claim if it is still ours (the next trigger may take it)."""
        self.stop_heartbeat()
        with _claim_lock(self.run_dir):
            if self.owned():
                self.marker.unlink(missing_ok=True)

    def __bool__(self) -> bool:
        return True

    def __repr__(self) -> str:
        return f"Claim({self.run_dir}, owner={self.owner!r})"


def claim(
    run_dir: str | Path,
    stale_s: float = 600.0,
    owner: str | None = None,
    *,
    deadline_s: float | None = None,
    identity: dict[str, Any] | None = None,
) -> Claim | None:
    """Claim a survey's run folder; None when it is processed or a live run holds it.

    The decision (read the claim, judge it stale, write ours) happens under an ``flock`` on the
    folder's ``.claim.lock``, so of any number of processes racing for a free or stale claim exactly
    one wins. ``deadline_s`` caps the whole run (a backstop for a hung but living process; keep it
    longer than the longest possible run). ``identity`` (site, survey, version) is recorded in the
    folder the first time it is claimed.
    """
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    owner = owner or f"{socket.gethostname()}:{os.getpid()}"
    with _claim_lock(d):
        if is_processed(d):
            return None
        if claim_is_stale(d, stale_s) is False:
            return None
        now = time.time()
        token = uuid.uuid4().hex
        write_json_atomic(
            d / CLAIM_MARKER,
            {
                "owner": owner,
                "token": token,
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "at": datetime.now(UTC).isoformat(),
                "t": now,
                "deadline": now + deadline_s if deadline_s else None,
            },
        )
        if identity and not (d / IDENTITY_MARKER).is_file():
            write_json_atomic(d / IDENTITY_MARKER, identity)
    return Claim(d, token, owner)


def release(run_dir: str | Path) -> None:
    """Drop a folder's claim whoever holds it (prefer ``Claim.release``, which drops only its own)."""
    d = Path(run_dir)
    if d.is_dir():
        with _claim_lock(d):
            (d / CLAIM_MARKER).unlink(missing_ok=True)
