"""Sites and their repeated surveys: the registry, survey completeness, run folders, processed markers.

Pure library code (no Prefect): the service's flows, watcher and nightly schedule use it.

A registry file (YAML or JSON) maps a site id to its BIM file(s), config, and the folder its
surveys are uploaded to::

    runs_root: runs                 # run folders go to runs/<site>/<survey>/ (relative to this file)
    sites:
      tower-a:
        bim: [models/tower-a.ifc]
        config: configs/tower-a.yaml
        survey_root: uploads/tower-a  # each sub-folder is one survey (images and/or .mcap files)
        preset: default

A survey is *complete* when it holds a ``.complete`` marker, or (with a warning) when nothing in
its folder changed for ``quiet_s`` seconds. Each version of an upload is processed exactly once:
a run claims its run folder (``.claimed``, taken under an ``flock`` and kept alive by a heartbeat
process), writes ``.processed`` with the upload's fingerprint when it succeeds, and an upload that
changes after that is processed again as a new version in ``<survey>-v2``, ``<survey>-v3``, ...
Uploads are only read: nothing here deletes, moves or rewrites a user's files.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from bim_align import __version__
from bim_align.align.alignment_file import load_alignment
from bim_align.errors import BimAlignError, InputError
from bim_align.io.images import IMAGE_SUFFIXES
from bim_align.progress.history import StatusChange, status_changes
from bim_align.progress.records import read_elements_json, status_counts
from bim_align.progress.status import STATUSES, ElementProgress
from bim_align.run_folder import write_json_atomic

MCAP_SUFFIXES = {".mcap"}
COMPLETE_MARKER = ".complete"
CLAIM_MARKER = ".claimed"
CLAIM_LOCK = ".claim.lock"
PROCESSED_MARKER = ".processed"
FAILED_MARKER = ".failed"
ATTEMPTS_MARKER = ".attempts"
IDENTITY_MARKER = ".survey.json"
"""Which upload (site, survey, version) a run folder belongs to; written on the first claim."""
_ID = re.compile(r"^[a-z0-9][a-z0-9-]{0,62}$")


def slug(text: str) -> str:
    """Lowercase letters, digits and dashes (what Prefect artifact keys allow)."""
    s = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    return s or "run"


class Site(BaseModel):
    """One site: its BIM, its config and where its surveys arrive."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)
    id: str
    """Site id: lowercase letters, digits and dashes (used in paths and artifact keys)."""
    bim: list[Path]
    """BIM file(s) of the site."""
    survey_root: Path
    """Folder whose sub-folders are the site's surveys."""
    config: Path | None = None
    """YAML/JSON config overrides for this site."""
    preset: str = "default"
    """Config preset the site's runs start from."""
    correspondences: Path | None = None
    """Annotated correspondences for evaluation (optional)."""
    bim_units: str | None = None
    """Units of a mesh BIM (mm, cm, m); IFC files carry their own."""
    stop_after: str | None = None
    """Run the pipeline only up to and including this stage (e.g. 'sfm' for reconstruction only)."""

    @field_validator("id")
    @classmethod
    def _valid_id(cls, v: str) -> str:
        if not _ID.match(v):
            raise ValueError(f"site id {v!r} must be lowercase letters, digits and dashes")
        return v


class SiteRegistry(BaseModel):
    """The registry file's content, paths resolved against the file's folder."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)
    runs_root: Path = Path("runs")
    """Where run folders go: ``runs_root/<site>/<survey>/``."""
    quiet_s: float = Field(300.0, gt=0)
    """A survey without a ``.complete`` marker is complete when nothing in its folder changed this long
    (seconds). Long on purpose: a stalled copy must not pass for a finished one."""
    nightly_cron: str = "0 2 * * *"
    """Cron schedule of the nightly processing of every not-yet-processed survey."""
    claim_heartbeat_s: float = Field(30.0, gt=0)
    """How often a running survey refreshes its claim (seconds)."""
    claim_stale_s: float = Field(600.0, gt=0)
    """A claim whose heartbeat is older than this was left by a dead run and may be taken over
    (seconds; at least 3 heartbeats). A live run's heartbeat keeps its claim however long it runs."""
    max_attempts: int = Field(3, ge=1)
    """Runs of one upload that may fail on errors not known to be deterministic before it is marked failed."""
    sites: dict[str, Site] = Field(default_factory=dict)
    """Site id -> site."""
    path: Path | None = None
    """The registry file this was read from."""

    @model_validator(mode="after")
    def _stale_after_heartbeats(self) -> SiteRegistry:
        if self.claim_stale_s < 3 * self.claim_heartbeat_s:
            raise ValueError(f"claim_stale_s ({self.claim_stale_s:g} s) must be at least 3 x claim_heartbeat_s "
                             f"({self.claim_heartbeat_s:g} s), or a live run's claim could be taken over")
        return self

    def site(self, site_id: str) -> Site:
        if site_id not in self.sites:
            known = ", ".join(sorted(self.sites)) or "none"
            raise InputError(f"site {site_id!r} is not in the registry {self.path} (known sites: {known})")
        return self.sites[site_id]

    def run_dir(self, site_id: str, survey: str) -> Path:
        """The run folder of one survey of one site."""
        return self.runs_root / self.site(site_id).id / safe_name(survey, "survey")

    def site_dir(self, site_id: str) -> Path:
        return self.runs_root / self.site(site_id).id


def safe_name(name: str, what: str) -> str:
    """A single path component; refuses separators and '..' (names come from uploads and events)."""
    if not name or name in (".", "..") or "/" in name or "\\" in name or "\x00" in name:
        raise InputError(f"{what} name {name!r} is not a plain folder name")
    return name


def load_registry(path: str | Path) -> SiteRegistry:
    """Read a registry file; relative paths are relative to its folder."""
    p = Path(path).resolve()
    if not p.is_file():
        raise InputError(f"site registry {p} does not exist; write one (see docs/SERVICE.md)")
    try:
        raw = json.loads(p.read_text()) if p.suffix.lower() == ".json" else yaml.safe_load(p.read_text())
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise InputError(f"site registry {p} does not parse: {e}") from e
    raw = raw or {}
    if not isinstance(raw, dict):
        raise InputError(f"site registry {p} must hold a mapping with 'sites'")
    base = p.parent

    def rel(v: Any) -> Any:
        return v if v is None else str((base / Path(v)).resolve()) if not Path(v).is_absolute() else str(v)

    sites = {}
    for sid, entry in (raw.get("sites") or {}).items():
        if not isinstance(entry, dict):
            raise InputError(f"site {sid!r} in {p} must be a mapping")
        e = dict(entry)
        bims = e.get("bim", [])
        e["bim"] = [rel(b) for b in ([bims] if isinstance(bims, str) else bims)]
        for key in ("survey_root", "config", "correspondences"):
            if key in e:
                e[key] = rel(e[key])
        sites[str(sid)] = {"id": str(sid), **e}
    data = {k: v for k, v in raw.items() if k != "sites"}
    data["runs_root"] = rel(data.get("runs_root", "runs"))
    try:
        return SiteRegistry.model_validate({**data, "sites": sites, "path": str(p)})
    except ValidationError as e:
        raise InputError(f"site registry {p} is invalid: {e}") from e


# --- what an upload may contain -------------------------------------------------------------------


def classify_upload(root: str | Path, path: str | Path) -> str | None:
    """Why ``path`` must not be ingested from the upload ``root``, or None when it may be.

    Accepted: regular image or MCAP files (and the ``.complete`` marker) inside ``root``.
    Refused: paths with '..', anything resolving outside the root, symlinks, other file types.
    """
    root_r = Path(root).resolve()
    p = Path(path)
    if ".." in p.parts:
        return "path contains '..'"
    p = Path(os.path.abspath(p if p.is_absolute() else Path(root) / p))
    base = None
    for candidate in (Path(os.path.abspath(root)), root_r):
        try:
            rel = p.relative_to(candidate)
            base = candidate
            break
        except ValueError:
            continue
    if base is None:
        return f"path escapes the upload root {root_r}"
    # Any symlink below the root (file or folder) could point anywhere: refuse rather than follow.
    cur = base
    for part in rel.parts:
        cur = cur / part
        if cur.is_symlink():
            return "symlink (not followed)"
    try:
        p.resolve().relative_to(root_r)
    except ValueError:
        return f"path escapes the upload root {root_r}"
    if p.name == COMPLETE_MARKER:
        return None
    if p.exists() and not p.is_file():
        return "not a regular file"
    suffix = p.suffix.lower()
    if suffix not in IMAGE_SUFFIXES and suffix not in MCAP_SUFFIXES:
        return f"not an image or MCAP file ({suffix or 'no suffix'})"
    return None


class SurveyState(BaseModel):
    """What a survey folder holds right now."""

    model_config = ConfigDict(extra="forbid")
    name: str
    path: str
    complete: bool
    reason: str
    completeness: Literal["marker", "quiet_time"] | None = None
    """What decided completeness: the ``.complete`` marker, or only that nothing changed for quiet_s."""
    accepted: list[str] = Field(default_factory=list)
    """Image and MCAP files that may be ingested (names relative to the survey folder)."""
    refused: dict[str, str] = Field(default_factory=dict)
    """Name -> why it is not ingested."""
    stats: dict[str, tuple[int, int]] = Field(default_factory=dict)
    """Accepted name -> (size in bytes, mtime in ns) when the folder was read: the upload's fingerprint."""
    newest_mtime: float | None = None
    """Latest change of anything in the folder: its entries (hidden partial files too) and the folder itself."""


def survey_state(survey_dir: str | Path, root: str | Path, quiet_s: float, now: float | None = None) -> SurveyState:
    """Completeness of one survey folder under the upload ``root``.

    Quiet time counts from the latest change of *anything* in the folder: the folder's own mtime
    (an entry created, renamed or deleted), hidden partial files (``.IMG_1.jpg.part`` growing) and
    refused files, not only the accepted files, whose mtimes ``cp -p``/``rsync -t`` set to the
    camera's time and so say nothing about when they arrived.
    """
    d = Path(survey_dir)
    now = time.time() if now is None else now
    why = None
    if ".." in d.parts:
        why = "path contains '..'"
    elif d.is_symlink():
        why = "symlink (not followed)"
    elif not d.resolve().is_relative_to(Path(root).resolve()):
        why = "path escapes the upload root"
    if why is not None:
        return SurveyState(name=d.name, path=str(d), complete=False, reason=f"survey folder refused: {why}")
    accepted: list[str] = []
    refused: dict[str, str] = {}
    stats: dict[str, tuple[int, int]] = {}
    newest: float | None = None
    newest_name = ""
    marker = False

    def seen(p: Path) -> os.stat_result | None:
        nonlocal newest, newest_name
        try:
            st = p.lstat()
        except FileNotFoundError:  # renamed or removed while we looked: the folder's mtime covers it
            return None
        if newest is None or st.st_mtime >= newest:  # ties: name the entry, not the folder
            newest, newest_name = st.st_mtime, p.name
        return st

    if d.is_dir():
        seen(d)
    for p in sorted(d.iterdir()) if d.is_dir() else []:
        if p.name == COMPLETE_MARKER:
            why = classify_upload(root, p)
            if why is None:
                marker = True
            else:
                refused[p.name] = why
            continue
        st = seen(p)
        if st is None or p.name.startswith("."):
            continue  # partial-upload temp files (.foo.jpg.part) and OS clutter: they only delay quiet time
        why = classify_upload(root, p)
        if why is not None:
            refused[p.name] = why
            continue
        accepted.append(p.name)
        stats[p.name] = (st.st_size, st.st_mtime_ns)
    if not accepted:
        return SurveyState(name=d.name, path=str(d), complete=False, reason="no image or MCAP files yet",
                           refused=refused, newest_mtime=newest)
    age = now - (newest if newest is not None else now)
    completeness: Literal["marker", "quiet_time"] | None = None
    if marker:
        complete, completeness, reason = True, "marker", f"{COMPLETE_MARKER} marker present"
    elif age >= quiet_s:
        complete, completeness = True, "quiet_time"
        reason = (f"no {COMPLETE_MARKER} marker: nothing changed for {age:.0f} s (quiet time {quiet_s:.0f} s), "
                  f"so taken as complete; if the upload resumes, the changed upload is processed again as a "
                  f"new version. Upload tools should write {COMPLETE_MARKER} when done")
    else:
        complete = False
        what = "the folder" if newest_name == d.name else newest_name
        reason = f"files changed {age:.0f} s ago ({what}; quiet time {quiet_s:.0f} s)"
    return SurveyState(name=d.name, path=str(d), complete=complete, reason=reason, completeness=completeness,
                       accepted=accepted, refused=refused, stats=stats, newest_mtime=newest)


def list_surveys(site: Site, quiet_s: float, now: float | None = None) -> list[SurveyState]:
    """Every survey folder of a site, with its completeness."""
    root = site.survey_root
    if not root.is_dir():
        return []
    return [survey_state(p, root, quiet_s, now) for p in sorted(root.iterdir())
            if (p.is_dir() or p.is_symlink()) and not p.name.startswith(".")]


class UploadChangedError(BimAlignError):
    """An accepted file changed between reading the survey folder and staging it: the upload is still moving."""


class ClaimLostError(BimAlignError):
    """This run's claim was taken over (its heartbeat went stale): another run owns the survey now."""


def stage_upload(state: SurveyState, dest: str | Path) -> tuple[Path, Path | None]:
    """Give the run its own view of the accepted files: (image folder, MCAP file or None).

    ``dest`` is rebuilt from scratch every time (staged into a temporary sibling, then swapped in),
    so a photo deleted from the upload is gone and a replaced one has its new content. Files are
    hard-linked (copied across file systems); the upload itself is never touched, and refused files
    (symlinks, other types) never reach the pipeline. Raises UploadChangedError when a file no
    longer matches ``state`` (the upload is still being written).
    """
    dest = Path(dest)
    src_dir = Path(state.path)
    mcaps = [n for n in state.accepted if Path(n).suffix.lower() in MCAP_SUFFIXES]
    images = [n for n in state.accepted if n not in mcaps]
    if not images and len(mcaps) > 1:
        raise InputError(f"survey {src_dir} holds {len(mcaps)} MCAP files and no images; upload one log per survey")
    dest.parent.mkdir(parents=True, exist_ok=True)
    # Temporary names in run_folder's leftover pattern, so a killed staging is swept at the next start.
    tmp = dest.with_name(f".{dest.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir()
    try:
        for name in images + mcaps:
            src, dst = src_dir / name, tmp / name
            try:
                try:
                    os.link(src, dst, follow_symlinks=False)
                except OSError:
                    shutil.copy2(src, dst, follow_symlinks=False)
                st = dst.lstat()
            except FileNotFoundError as e:
                raise UploadChangedError(f"survey {src_dir}: {name} disappeared while staging it") from e
            want = state.stats.get(name)
            if want is not None and (st.st_size, st.st_mtime_ns) != tuple(want):
                raise UploadChangedError(f"survey {src_dir}: {name} changed while staging it")
        # upload/ is wholly the service's (links to the user's files): swap the folder, do not merge.
        old = dest.with_name(f".{dest.name}.{uuid.uuid4().hex[:8]}.old")
        if dest.exists() or dest.is_symlink():
            os.replace(dest, old)
        os.replace(tmp, dest)
        if old.is_dir() and not old.is_symlink():
            shutil.rmtree(old, ignore_errors=True)
        elif old.exists() or old.is_symlink():
            old.unlink()
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    if images:
        return dest, None
    return dest, (dest / mcaps[0]) if mcaps else None


# --- fingerprints -----------------------------------------------------------------------------------


def upload_files(state: SurveyState) -> list[dict[str, Any]]:
    """The accepted files as read: name, size, mtime (ns). Stored in ``.processed`` to say what was processed."""
    out = []
    for name in state.accepted:
        if name in state.stats:
            size, mtime_ns = state.stats[name]
        else:  # a state built by hand
            st = (Path(state.path) / name).stat()
            size, mtime_ns = st.st_size, st.st_mtime_ns
        out.append({"name": name, "size": int(size), "mtime_ns": int(mtime_ns)})
    return out


def upload_fingerprint(state: SurveyState) -> str:
    """Names, sizes and modification times of a survey's accepted files: changes when the upload does."""
    h = hashlib.sha256()
    for f in upload_files(state):
        h.update(f"{f['name']}\0{f['size']}\0{f['mtime_ns']}\n".encode())
    return h.hexdigest()


def inputs_fingerprint(site: Site, state: SurveyState) -> str:
    """The upload plus everything else a run of it reads: the site's entry, its BIM/config/correspondence
    files (size and mtime) and bim-align's version. A deterministic failure is retried when this changes
    (a new photo, a fixed BIM or config, an upgrade), not every night."""
    h = hashlib.sha256(upload_fingerprint(state).encode())
    h.update(site.model_dump_json().encode())
    for p in [*site.bim, site.config, site.correspondences]:
        if p is None:
            continue
        try:
            st = Path(p).stat()
            h.update(f"{p}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{p}\0missing\n".encode())
    h.update(__version__.encode())
    return h.hexdigest()


# --- claims: one live run per run folder ----------------------------------------------------------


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
                [sys.executable, "-I", "-c", _HEARTBEAT, str(self.marker), self.token, str(every_s), str(os.getpid())],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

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


def claim(run_dir: str | Path, stale_s: float = 600.0, owner: str | None = None, *,
          deadline_s: float | None = None, identity: dict[str, Any] | None = None) -> Claim | None:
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
        write_json_atomic(d / CLAIM_MARKER, {
            "owner": owner, "token": token, "host": socket.gethostname(), "pid": os.getpid(),
            "at": datetime.now(UTC).isoformat(), "t": now,
            "deadline": now + deadline_s if deadline_s else None})
        if identity and not (d / IDENTITY_MARKER).is_file():
            write_json_atomic(d / IDENTITY_MARKER, identity)
    return Claim(d, token, owner)


def release(run_dir: str | Path) -> None:
    """Drop a folder's claim whoever holds it (prefer ``Claim.release``, which drops only its own)."""
    d = Path(run_dir)
    if d.is_dir():
        with _claim_lock(d):
            (d / CLAIM_MARKER).unlink(missing_ok=True)


# --- processed once per upload version -----------------------------------------------------------


def is_processed(run_dir: str | Path) -> bool:
    return (Path(run_dir) / PROCESSED_MARKER).is_file()


def _finish(d: Path, claim_: Claim | None) -> None:
    if claim_ is not None:
        claim_.release()
    else:
        release(d)


def _check_owned(claim_: Claim | None) -> None:
    if claim_ is not None and not claim_.owned():
        claim_.stop_heartbeat()
        raise ClaimLostError(f"run folder {claim_.run_dir}: the claim was taken over by another run "
                             f"(this run's heartbeat went stale); its result is not marked")


def mark_processed(run_dir: str | Path, info: dict[str, Any], state: SurveyState | None = None,
                   claim: Claim | None = None) -> None:
    """Write ``.processed`` (with the upload's fingerprint and files when ``state`` is given) and release.

    With ``claim``, refuses (ClaimLostError) when the claim is no longer this run's."""
    d = Path(run_dir)
    _check_owned(claim)
    data: dict[str, Any] = {"at": datetime.now(UTC).isoformat(), **info}
    if state is not None:
        data.update(upload=upload_fingerprint(state), files=upload_files(state), completeness=state.completeness)
    prior = _read_json(d / FAILED_MARKER)
    if prior:
        data["earlier_failure"] = prior
    write_json_atomic(d / PROCESSED_MARKER, data)
    (d / FAILED_MARKER).unlink(missing_ok=True)
    (d / ATTEMPTS_MARKER).unlink(missing_ok=True)
    _finish(d, claim)


def processed_fingerprint(run_dir: str | Path) -> str | None:
    """The upload fingerprint recorded in ``.processed`` (None for markers written before fingerprints)."""
    fp = _read_json(Path(run_dir) / PROCESSED_MARKER).get("upload")
    return fp if isinstance(fp, str) else None


def mark_failed(run_dir: str | Path, state: SurveyState, error: str, site: Site | None = None,
                claim: Claim | None = None) -> None:
    """Remember that this upload failed for a reason retrying cannot fix, and release the claim.

    Not retried until the upload (or, with ``site``, the site's BIM/config or bim-align) changes."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    _check_owned(claim)  # a taken-over run must not mark the new owner's folder
    data: dict[str, Any] = {"at": datetime.now(UTC).isoformat(), "error": error,
                            "upload": upload_fingerprint(state)}
    if site is not None:
        data["inputs"] = inputs_fingerprint(site, state)
    write_json_atomic(d / FAILED_MARKER, data)
    (d / ATTEMPTS_MARKER).unlink(missing_ok=True)
    _finish(d, claim)


def failed_unchanged(run_dir: str | Path, state: SurveyState, site: Site | None = None) -> bool:
    """True when the upload failed deterministically before and nothing it depends on changed since."""
    data = _read_json(Path(run_dir) / FAILED_MARKER)
    if not data:
        return False
    if site is not None and "inputs" in data:
        return data["inputs"] == inputs_fingerprint(site, state)
    return data.get("upload") == upload_fingerprint(state)


def record_attempt(run_dir: str | Path, site: Site, state: SurveyState, error: str) -> int:
    """Count a failure that may be transient on these inputs; returns how many there were in a row."""
    d = Path(run_dir)
    fp = inputs_fingerprint(site, state)
    data = _read_json(d / ATTEMPTS_MARKER)
    if data.get("inputs") != fp:
        data = {"inputs": fp, "errors": []}
    data["errors"] = [*data.get("errors", []), {"at": datetime.now(UTC).isoformat(), "error": error}][-5:]
    data["count"] = int(data.get("count", 0)) + 1
    write_json_atomic(d / ATTEMPTS_MARKER, data)
    return data["count"]


# --- which run folder an upload goes to -------------------------------------------------------------


def version_dir(base: str | Path, version: int) -> Path:
    """Version 1 of a survey is ``runs/<site>/<survey>``; later versions are ``<survey>-v<N>`` beside it."""
    base = Path(base)
    return base if version == 1 else base.with_name(f"{base.name}-v{version}")


class SurveyPlan(BaseModel):
    """What to do with a complete upload now, and in which run folder."""

    model_config = ConfigDict(extra="forbid")
    site: str
    survey: str
    version: int
    run_dir: Path
    action: Literal["process", "processed", "failed", "busy", "conflict"]
    """process: claim run_dir and run; processed: the latest version holds this upload; failed: it failed
    deterministically on the same inputs; busy: a live run holds run_dir; conflict: the folder is another upload's."""
    reason: str
    upload: str
    """The upload's fingerprint."""


def _identity(d: Path) -> dict[str, Any]:
    return _read_json(d / IDENTITY_MARKER)


def plan_survey(registry: SiteRegistry, site_id: str, state: SurveyState, now: float | None = None) -> SurveyPlan:
    """Where and whether to process a complete upload: a new version when it changed after processing.

    Reads only (the watcher may see the run folders read-only)."""
    site = registry.site(site_id)
    base = registry.run_dir(site_id, state.name)
    fp = upload_fingerprint(state)

    def plan(version: int, d: Path, action: str, reason: str) -> SurveyPlan:
        return SurveyPlan.model_validate({"site": site_id, "survey": state.name, "version": version, "run_dir": d,
                                          "action": action, "reason": reason, "upload": fp})

    version, latest = 1, None
    while True:
        d = version_dir(base, version)
        ident = _identity(d)
        if ident and (ident.get("site"), ident.get("survey")) != (site_id, state.name):
            if version == 1:
                return plan(version, d, "conflict",
                            f"run folder {d} belongs to {ident.get('site')}/{ident.get('survey')} "
                            f"version {ident.get('version')}; rename the upload folder {state.path}")
            version += 1  # another upload's folder happens to carry this name: skip the number
            continue
        if not is_processed(d):
            break
        latest = (version, d)
        version += 1
    if latest is not None:
        done = processed_fingerprint(latest[1])
        # a marker from before fingerprints were recorded counts as this upload: no mass reprocessing
        if done is None or done == fp:
            return plan(latest[0], latest[1], "processed", f"processed in {latest[1]}")
    if failed_unchanged(d, state, site):
        return plan(version, d, "failed", f"failed before on these inputs ({d / FAILED_MARKER}); "
                                          "change the upload, the site's BIM or config to retry")
    if claim_is_stale(d, registry.claim_stale_s, now) is False:
        return plan(version, d, "busy", f"a live run holds {d / CLAIM_MARKER}")
    why = "new upload" if latest is None else f"the upload changed after version {latest[0]} was processed"
    return plan(version, d, "process", why)


def pending_surveys(registry: SiteRegistry, now: float | None = None) -> list[tuple[str, SurveyState]]:
    """(site id, survey) for every complete upload whose current version is not processed yet.

    A survey whose run failed on bad input is left out until its inputs change; one a live run holds too."""
    out = []
    for sid, site in sorted(registry.sites.items()):
        for st in list_surveys(site, registry.quiet_s, now):
            if st.complete and plan_survey(registry, sid, st, now).action == "process":
                out.append((sid, st))
    return out


# --- history across a site's surveys --------------------------------------------------------------


class SurveySummary(BaseModel):
    model_config = ConfigDict(extra="forbid")
    survey: str
    status: str
    """'processed', 'superseded' (a later version of the upload is processed), 'running', 'failed', 'pending'."""
    upload: str | None = None
    """The upload folder this run folder processed (differs from ``survey`` for versions 2 and later)."""
    version: int = 1
    completeness: str | None = None
    """'marker' or 'quiet_time' (no .complete marker: the upload may have been partial)."""
    processed_at: str | None = None
    images: int | None = None
    scale: float | None = None
    stages: dict[str, str] = Field(default_factory=dict)
    """Stage -> status from run.json."""
    rmse_px: dict[str, float] = Field(default_factory=dict)
    """Stage -> mean 2D RMSE (px), when metrics exist."""
    rmse_cm: dict[str, float] = Field(default_factory=dict)
    """Stage -> mean 3D RMSE (cm), when metrics exist."""
    survey_date: str | None = None
    """The survey's date as the progress stage found it (its earliest photo)."""
    progress: dict[str, int] = Field(default_factory=dict)
    """Status -> number of BIM elements (``progress/elements.json``); empty without a progress stage."""
    compared_with: str | None = None
    """The earlier survey ``changed`` is measured against: the last processed one with progress before it."""
    changed: list[StatusChange] = Field(default_factory=list)
    """Elements whose status differs from ``compared_with``'s."""


def _read_json(p: Path) -> dict[str, Any]:
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except (OSError, json.JSONDecodeError):
        return {}


def _progress_records(run_dir: Path) -> tuple[list[ElementProgress], dict[str, Any]] | None:
    p = run_dir / "progress" / "elements.json"
    if not p.is_file():
        return None
    try:
        return read_elements_json(p)
    except (OSError, ValueError, KeyError):
        return None


def summarize_site(registry: SiteRegistry, site_id: str) -> list[SurveySummary]:
    """One row per survey run folder of the site (earlier results stay; this reads them all).

    With the progress stage's records, each row counts its elements per status and lists those
    whose status changed since the previous processed survey with records (superseded and failed
    runs are never the reference).
    """
    site_dir = registry.site_dir(site_id)
    rows: list[SurveySummary] = []
    progress: dict[str, list[ElementProgress]] = {}
    for d in sorted(p for p in site_dir.iterdir() if p.is_dir() and not p.name.startswith(".")) \
            if site_dir.is_dir() else []:
        log = _read_json(d / "run.json")
        stages = {k: str(v.get("status")) for k, v in (log.get("stages") or {}).items()}
        done = _read_json(d / PROCESSED_MARKER)
        if done:
            status = "processed"
        elif (d / FAILED_MARKER).is_file() or any(s == "failed" for s in stages.values()):
            status = "failed"
        elif (d / CLAIM_MARKER).exists():
            status = "running"
        else:
            status = "pending"
        align = load_alignment(d / "alignment.json")
        metrics = _read_json(d / "metrics.json")
        survey = _read_json(d / "survey.json")
        px, cm = {}, {}
        for stage, m in (metrics.get("stages") or {}).items():
            if isinstance(m, dict):
                if "mean" in (m.get("rmse_px") or {}):
                    px[stage] = float(m["rmse_px"]["mean"])
                if "mean" in (m.get("rmse_cm") or {}):
                    cm[stage] = float(m["rmse_cm"]["mean"])
        ident = _identity(d)
        prog = _progress_records(d)
        if prog is not None:
            progress[d.name] = prog[0]
        rows.append(SurveySummary(
            survey=d.name, status=status, upload=ident.get("survey", d.name), version=int(ident.get("version", 1)),
            completeness=done.get("completeness"), processed_at=done.get("at"),
            images=len(survey["images"]) if isinstance(survey.get("images"), list) else None,
            scale=align.scale if align else None, stages=stages, rmse_px=px, rmse_cm=cm,
            survey_date=(prog[1].get("survey_date") if prog else None),
            progress=status_counts(prog[0]) if prog else {}))
    latest: dict[str, int] = {}
    for r in rows:
        if r.status == "processed":
            latest[r.upload or r.survey] = max(latest.get(r.upload or r.survey, 0), r.version)
    for r in rows:
        if r.status == "processed" and r.version < latest[r.upload or r.survey]:
            r.status = "superseded"
    reference: str | None = None
    for r in rows:
        if r.survey in progress and reference is not None:
            r.compared_with = reference
            r.changed = status_changes(progress[reference], progress[r.survey])
        if r.status == "processed" and r.survey in progress:
            reference = r.survey
    return rows


MAX_CHANGES_LISTED = 100
"""Changed elements listed per survey in summary.md at most (summary.json has them all)."""


def summary_markdown(site_id: str, rows: list[SurveySummary]) -> str:
    """A table of a site's surveys: status, images, scale, the final stage's errors, the element
    counts per status and how many changed; then, per survey, the elements whose status changed."""
    lines = [f"# Site {site_id}: {len(rows)} survey(s)", "",
             "| survey | status | processed | images | scale | final stage | 2D RMSE (px) | 3D RMSE (cm) | "
             + " | ".join(STATUSES) + " | changed |",
             "|---|---|---|---|---|---|---|---|" + "---|" * (len(STATUSES) + 1)]
    for r in rows:
        final = next((s for s in ("fine", "coarse", "icp", "init") if s in r.rmse_px), None)
        px = f"{r.rmse_px[final]:.2f}" if final else "-"
        cm = f"{r.rmse_cm[final]:.2f}" if final and final in r.rmse_cm else "-"
        scale = f"{r.scale:.6g}" if r.scale is not None else "-"
        counts = " | ".join(str(r.progress.get(s, 0)) if r.progress else "-" for s in STATUSES)
        changed = str(len(r.changed)) if r.compared_with else "-"
        lines.append(f"| {r.survey} | {r.status} | {r.processed_at or '-'} | {r.images if r.images is not None else '-'}"
                     f" | {scale} | {final or '-'} | {px} | {cm} | {counts} | {changed} |")
    for r in rows:
        if not r.compared_with:
            continue
        lines += ["", f"## {r.survey}: {len(r.changed)} element(s) changed since {r.compared_with}"]
        if r.changed:
            lines += ["", "| element | id | storey | before | after |", "|---|---|---|---|---|"]
            lines += [f"| {c.name or '-'} | {c.id} | {c.storey or '-'} | {c.before or '(not in the BIM)'} | "
                      f"{c.after or '(not in the BIM)'} |" for c in r.changed[:MAX_CHANGES_LISTED]]
            if len(r.changed) > MAX_CHANGES_LISTED:
                lines.append(f"\n... and {len(r.changed) - MAX_CHANGES_LISTED} more in summary.json.")
    quiet = [r.survey for r in rows if r.completeness == "quiet_time"]
    if quiet:
        lines += ["", f"Taken as complete by quiet time, with no {COMPLETE_MARKER} marker (check they are whole): "
                  + ", ".join(quiet)]
    return "\n".join(lines) + "\n"


def progress_table_rows(rows: list[SurveySummary]) -> list[dict[str, Any]]:
    """Per survey with progress records: its date, the count of each status and how many changed."""
    return [{"survey": r.survey, "status": r.status, "survey_date": r.survey_date,
             **{s: r.progress.get(s, 0) for s in STATUSES},
             "compared_with": r.compared_with, "changed": len(r.changed) if r.compared_with else None}
            for r in rows if r.progress]


def changes_table_rows(rows: list[SurveySummary]) -> list[dict[str, Any]]:
    """One row per element whose status changed, per survey (the site's table of changes)."""
    return [{"survey": r.survey, "compared_with": r.compared_with, "element": c.name, "id": c.id,
             "ifc_class": c.ifc_class, "storey": c.storey, "before": c.before, "after": c.after}
            for r in rows for c in r.changed]


def write_site_summary(registry: SiteRegistry, site_id: str) -> Path:
    """``runs/<site>/summary.md`` and ``summary.json``; returns the markdown path."""
    rows = summarize_site(registry, site_id)
    d = registry.site_dir(site_id)
    d.mkdir(parents=True, exist_ok=True)
    (d / "summary.json").write_text(json.dumps([r.model_dump(mode="json") for r in rows], indent=2))
    md = d / "summary.md"
    md.write_text(summary_markdown(site_id, rows))
    return md
