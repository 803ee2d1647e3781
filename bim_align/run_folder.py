"""The run folder (the output contract in ARCHITECTURE.md) and ``run.json``.

The folder belongs to the run, and the run to bim-align: ``RunFolder.claim_for_run`` refuses an
``--out`` that is neither new, empty, nor a folder bim-align wrote. Inside it a stage replaces only
what it owns: ``atomic_dir`` moves a stage's files into place one by one and removes only the files
it wrote there before (recorded in a hidden manifest), ``scratch_dir`` clears only a stage's own
scratch entries, so a file someone else put in ``sfm/``, ``dense/`` or ``work/sfm/`` survives.

``run.json`` tells the truth about the last run: a top-level ``status`` (``running`` from the start,
then ``ok``, ``needs_review``, ``failed`` or ``interrupted``), its ``run_id``, the stages it ran, and
``files``: every output a stage of some run named, with its sha256, the run that produced it and
the last run that used it. When a run ends, the outputs of earlier runs that no longer belong with
it (its stages did not confirm them, or something upstream of them was recomputed or failed) are
moved aside into ``.stale/<their run id>/``, so a failed run never leaves an earlier run's
alignment or report looking like its own; a later cache hit can take them back (``restore_stale``).
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import re
import shutil
import time
import uuid
from collections.abc import Iterable, Iterator, Mapping
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

from bim_align.errors import InputError
from bim_align.hashing import sha256_file

try:  # POSIX advisory locks; elsewhere a run folder is not locked
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

LOCK_NAME = ".bim-align.lock"
"""Hidden file a running run holds an exclusive lock on (released when it finishes or its process ends)."""
_HELD: dict[Path, int] = {}
"""Run folders this process holds: resolved path -> the lock file's descriptor."""


def _lock_run_folder(root: Path) -> None:
    """Hold ``root``'s run lock, or refuse (``InputError``) a folder another live run holds.

    Two runs writing one folder at once would replace each other's stage outputs (seen when a benchmark
    started a second run into a folder a first was still reconstructing). The lock is the kernel's
    (``flock``): a crashed or killed run holds nothing, so no stale lock ever needs clearing by hand.
    """
    if fcntl is None or root in _HELD:
        return
    path = root / LOCK_NAME
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise InputError(
            f"output folder {root} is in use by another bim-align run (process {holder}); wait for it "
            f"to finish, or give another --out"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD[root] = fd


def release_run_folder(root: str | Path) -> None:
    """Let go of ``root``'s run lock if this process holds it (a finished run; the file stays)."""
    fd = _HELD.pop(Path(root).resolve(), None)
    if fd is not None:
        os.close(fd)


_VERSIONED = (
    "bim-align",
    "numpy",
    "torch",
    "pycolmap",
    "open3d-cpu",
    "open3d",
    "trimesh",
    "prefect",
    "pydantic",
    "onnxruntime",
    "opencv-python-headless",
    "ifcopenshell",
    "gsplat",
)

TOOL = "bim-align"
"""``run.json``'s ``tool``: marks a folder as one bim-align wrote (and may write again)."""

RUNNING, OK, NEEDS_REVIEW, FAILED, INTERRUPTED = "running", "ok", "needs_review", "failed", "interrupted"
STATUSES = (RUNNING, OK, NEEDS_REVIEW, FAILED, INTERRUPTED)
EXIT_CODES: dict[str, int] = {OK: 0, NEEDS_REVIEW: 3, FAILED: 1, INTERRUPTED: 130}
"""``bim-align run``'s exit status per final run status (130: the shell's code for an interrupt)."""

MANIFEST = ".bim-align-owned.json"
"""Hidden file in a folder bim-align writes: the entries it wrote there (the rest is someone else's)."""
STALE_DIR = ".stale"
"""Where outputs of earlier runs that the last run did not produce or confirm are moved."""
KEEP_STALE_SETS = 2
"""Moved-aside sets kept in ``.stale/`` (older ones are deleted: they hold only bim-align's files)."""
MAX_PREVIOUS_RUNS = 10
"""Summaries of earlier runs kept in ``run.json``'s ``previous_runs``."""

# The temporary names write_json_atomic / atomic_file / atomic_dir create: ".<name>.<8 hex>.tmp[.ext]"
# and ".<name>.<8 hex>.old". A kill leaves them behind; nothing else matches.
_LEFTOVER = re.compile(r"^\..+\.[0-9a-f]{8}\.(?:tmp(?:\.[^./]+)?|old)$")
_NOT_SWEPT = {".prefect", STALE_DIR}  # Prefect's own state; outputs we keep on purpose


def package_versions() -> dict[str, str]:
    out: dict[str, str] = {"python": platform.python_version()}
    for name in _VERSIONED:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


def _now() -> str:
    return datetime.now(UTC).isoformat()


def is_bim_align_log(log: Any) -> bool:
    """Whether a parsed ``run.json`` is one bim-align wrote (older ones carry no ``tool`` yet)."""
    if not isinstance(log, dict):
        return False
    if log.get("tool") == TOOL:
        return True
    return isinstance(log.get("stages"), dict) and "config" in log and isinstance(log.get("versions"), dict)


def needs_review(alignment: Mapping[str, Any] | None) -> bool:
    """The one rule for ``needs_review``: the final alignment's confidence is low."""
    conf = alignment.get("confidence") if isinstance(alignment, Mapping) else None
    return isinstance(conf, Mapping) and conf.get("level") == "low"


def run_status(path: str | Path) -> str:
    """The recorded status of the run in folder ``path``; ``failed`` when it has no readable record."""
    try:
        log = json.loads((Path(path) / "run.json").read_text())
    except (OSError, ValueError):
        return FAILED
    status = log.get("status") if isinstance(log, dict) else None
    return status if status in STATUSES else FAILED


def exit_code(path: str | Path) -> int:
    """``bim-align run``'s exit status for the run in ``path`` (see EXIT_CODES; a run still marked
    ``running`` when the command returns did not finish: 1)."""
    return EXIT_CODES.get(run_status(path), 1)


def outputs_of(art: Any) -> dict[str, dict[str, Any]]:
    """The run-folder files an artifact names (``files`` and a report's ``overlays``), by relative path.

    Files outside the run folder (absolute paths: the survey's photos) are not outputs of the run.
    """
    out: dict[str, dict[str, Any]] = {}
    root = Path(getattr(art, "run_dir", "") or ".")
    for ref in (getattr(art, "files", None) or {}).values():
        rel = str(getattr(ref, "path", ""))
        if rel and not Path(rel).is_absolute() and ".." not in Path(rel).parts:
            out[rel] = {"sha256": ref.sha256, "bytes": int(ref.bytes)}
    for rel in getattr(art, "overlays", None) or []:
        p = root / rel
        if not Path(rel).is_absolute() and ".." not in Path(rel).parts and p.is_file():
            out.setdefault(str(rel), {"sha256": sha256_file(p), "bytes": p.stat().st_size})
    return out


class RunFolder:
    """Paths of one run's outputs, and its ``run.json`` log."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    @classmethod
    def check_for_run(cls, path: str | Path, inputs: Iterable[str | Path | None] = ()) -> None:
        """Refuse (``InputError``) a folder a run must not write into; create nothing.

        A run may write into a new folder, an empty one, or one bim-align wrote (its ``run.json``).
        Hidden entries (bim-align's and the service's markers, ``.prefect/``) and the run's own
        inputs (a photo folder inside ``path``) do not make a folder foreign: no output can land on
        them.
        """
        p = Path(path).expanduser()
        if not p.exists():
            return
        if not p.is_dir():
            raise InputError(
                f"output folder {p} is a file; give a new or empty folder (or an earlier bim-align "
                f"run folder) as --out"
            )
        log_path = p / "run.json"
        if log_path.exists():
            try:
                log = json.loads(log_path.read_text())
            except (OSError, ValueError):
                log = None
            if is_bim_align_log(log):
                return
            raise InputError(
                f"output folder {p} holds a run.json that bim-align did not write; give a new or empty "
                f"folder as --out so nothing in {p} is overwritten"
            )
        own = [Path(i).expanduser().resolve() for i in inputs if i]

        def holds_input(entry: Path) -> bool:
            e = entry.resolve()
            return any(i == e or e in i.parents for i in own)

        foreign = sorted(e.name for e in p.iterdir() if not e.name.startswith(".") and not holds_input(e))
        if foreign:
            shown = ", ".join(foreign[:5]) + (f" and {len(foreign) - 5} more" if len(foreign) > 5 else "")
            raise InputError(
                f"output folder {p} is not empty and is not a bim-align run folder (no run.json): it "
                f"holds {shown}. Give a new or empty folder as --out so nothing in it is overwritten"
            )

    @classmethod
    def claim_for_run(cls, path: str | Path, inputs: Iterable[str | Path | None] = ()) -> RunFolder:
        """``check_for_run`` then the folder (created when new), held against any other live run until
        ``finish`` (``_lock_run_folder``): call before any work."""
        cls.check_for_run(path, inputs)
        try:
            run = cls(Path(path).expanduser())
        except OSError as e:
            raise InputError(f"output folder {path} cannot be created ({e}); give a writable --out") from e
        _lock_run_folder(run.root)
        return run

    # contract paths
    @property
    def run_json(self) -> Path:
        return self.root / "run.json"

    @property
    def survey_json(self) -> Path:
        return self.root / "survey.json"

    @property
    def sfm_dir(self) -> Path:
        return self.root / "sfm"

    @property
    def dense_dir(self) -> Path:
        return self.root / "dense"

    @property
    def dense_ply(self) -> Path:
        return self.dense_dir / "dense.ply"

    @property
    def building_ply(self) -> Path:
        return self.dense_dir / "building.ply"

    @property
    def priors_dir(self) -> Path:
        return self.root / "priors"

    def mask_dir(self, name: str) -> Path:
        return self.priors_dir / "masks" / name

    @property
    def depth_dir(self) -> Path:
        return self.priors_dir / "depth"

    @property
    def alignment_json(self) -> Path:
        return self.root / "alignment.json"

    @property
    def aligned_bim_ply(self) -> Path:
        return self.root / "aligned_bim.ply"

    @property
    def overlays_dir(self) -> Path:
        return self.root / "overlays"

    @property
    def metrics_json(self) -> Path:
        return self.root / "metrics.json"

    @property
    def report_md(self) -> Path:
        return self.root / "report.md"

    @property
    def report_html(self) -> Path:
        return self.root / "report.html"

    @property
    def progress_dir(self) -> Path:
        return self.root / "progress"

    @property
    def bim_frame_dir(self) -> Path:
        return self.root / "bim_frame"

    @property
    def stale_dir(self) -> Path:
        return self.root / STALE_DIR

    @property
    def work_dir(self) -> Path:
        """Scratch space of stages (databases, undistorted images); not part of the contract."""
        return self.root / "work"

    # run.json
    def read_log(self) -> dict[str, Any]:
        if self.run_json.is_file():
            try:
                log = json.loads(self.run_json.read_text())
            except json.JSONDecodeError:
                return {}
            return log if isinstance(log, dict) else {}
        return {}

    def write_log(self, data: dict[str, Any]) -> None:
        write_json_atomic(self.run_json, data)

    @property
    def run_id(self) -> str | None:
        """Id of the current (or last) run in this folder, from ``run.json``."""
        rid = self.read_log().get("run_id")
        return str(rid) if rid else None

    def write_json(self, path: str | Path, data: dict[str, Any]) -> None:
        """Write an output JSON (alignment.json, metrics.json) atomically, stamped with the ``run_id``
        of the run writing it, so the file says which run produced it."""
        rid = self.run_id
        write_json_atomic(path, {**data, "run_id": rid} if rid else data)

    def start(self, config: Any, device: str, extra: dict[str, Any] | None = None) -> str:
        """Begin a run: sweep a killed run's temporary files, move the last run's stage records into
        ``previous_runs``, record the resolved config, package versions and device with
        ``status: running`` and a new ``run_id`` (returned). Earlier runs' outputs stay until ``finish``
        decides which of them this run confirmed."""
        sweep_leftovers(self.root)
        log = self.read_log()
        previous = _summary_of_run(log)
        if previous is not None:
            log["previous_runs"] = ([*(log.get("previous_runs") or []), previous])[-MAX_PREVIOUS_RUNS:]
        for stale_key in ("error", "finished", "stale", "georef"):  # facts of the previous run only
            log.pop(stale_key, None)
        cfg = config.model_dump(mode="json") if hasattr(config, "model_dump") else config
        run_id = uuid.uuid4().hex
        log.update(
            {
                "tool": TOOL,
                "run_id": run_id,
                "status": RUNNING,
                "started": _now(),
                "config": cfg,
                "seed": cfg.get("seed") if isinstance(cfg, dict) else None,
                "versions": package_versions(),
                "device": device,
                "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
                "stages": {},
            }
        )
        log.setdefault("files", {})
        if extra:
            log.update(extra)
        self.write_log(log)
        return run_id

    def record_stage(
        self,
        name: str,
        status: str,
        wall_s: float,
        outputs: Mapping[str, Mapping[str, Any]] | None = None,
        **info: Any,
    ) -> None:
        """Record a stage's status and wall time; ``outputs`` (``outputs_of(artifact)``) are the files it
        produced or, served from cache, confirmed for this run."""
        log = self.read_log()
        log.setdefault("stages", {})[name] = {"status": status, "wall_s": round(wall_s, 3), **info}
        if outputs:
            rid = log.get("run_id")
            files = log.setdefault("files", {})
            for rel, ref in outputs.items():
                old = files.get(rel) or {}
                # Served from cache: the bytes an earlier run produced, confirmed for this one.
                kept = status == "cached" and old.get("sha256") == ref.get("sha256")
                files[rel] = {
                    "sha256": ref.get("sha256"),
                    "bytes": ref.get("bytes"),
                    "stage": name,
                    "run_id": old.get("run_id", rid) if kept else rid,
                    "seen": rid,
                }
        self.write_log(log)

    def note(self, **info: Any) -> None:
        """Add top-level facts to run.json (e.g. which segmenter and depth source were used)."""
        log = self.read_log()
        for k, v in info.items():
            if isinstance(v, dict) and isinstance(log.get(k), dict):
                log[k].update(v)
            else:
                log[k] = v
        self.write_log(log)

    def finish(self, status: str, error: str | None = None) -> str:
        """End the run: move aside the outputs that are not this run's (``_set_aside_unconfirmed``),
        then record the final status (``ok`` becomes ``needs_review`` when the final alignment's
        confidence is low) and return it."""
        if status not in (OK, FAILED, INTERRUPTED):
            raise ValueError(f"finish status must be ok, failed or interrupted, not {status!r}")
        log = self.read_log()
        rid = log.get("run_id")
        moved = self._set_aside_unconfirmed(log, status)
        if status == OK and (log.get("files") or {}).get("alignment.json", {}).get("seen") == rid:
            # lazy: alignment_file imports this module
            from bim_align.align.alignment_file import read_alignment

            if needs_review(read_alignment(self)):
                status = NEEDS_REVIEW
        log.update({"status": status, "finished": _now()})
        if error:
            log["error"] = error
        if moved:
            log["stale"] = moved
        self.write_log(log)
        release_run_folder(self.root)
        return status

    def _set_aside_unconfirmed(self, log: dict[str, Any], status: str) -> dict[str, list[str]]:
        """Move aside the outputs on disk that are not this run's.

        An earlier run's file goes to ``.stale/<its run id>/`` (when it still holds the bytes bim-align
        wrote; a changed file is someone's and stays) if a stage of this run that completed did not
        confirm it, or if its stage did not run this time and something upstream was recomputed or
        failed (a run of only cached stages, e.g. ``stop_after``, leaves the rest consistent). A file
        this run confirmed whose bytes are no longer the confirmed ones (an upstream stage served
        from cache, a failed later stage's file lying there) goes to ``.stale/unconfirmed-<run id>/``.
        """
        rid = log.get("run_id")
        stages = {
            k: (v or {}).get("status") for k, v in (log.get("stages") or {}).items() if isinstance(v, dict)
        }
        changed = status != OK or any(st != "cached" for st in stages.values())
        files: dict[str, Any] = log.get("files") or {}
        moved: dict[str, list[str]] = {}
        for rel in sorted(files):
            ref = files[rel]
            src = self.root / rel
            if not src.is_file():
                del files[rel]
                continue
            if ref.get("seen") != rid and not changed and ref.get("stage") not in stages:
                continue  # downstream of a run that only read from cache: still consistent
            ours = src.stat().st_size == ref.get("bytes") and sha256_file(src) == ref.get("sha256")
            if ref.get("seen") == rid:
                if ours:
                    continue
                owner = f"unconfirmed-{rid}"
            elif ours:
                owner = str(ref.get("run_id") or "unknown")
            else:
                del files[rel]
                continue
            del files[rel]
            dest = self.stale_dir / owner / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(src, dest)
            _remove_empty_parents(src.parent, self.root)
            moved.setdefault(f"{STALE_DIR}/{owner}", []).append(rel)
        if moved:
            _prune_stale(self.stale_dir, keep={Path(k).name for k in moved})
        return moved

    def restore_stale(self, outputs: Mapping[str, Mapping[str, Any]]) -> list[str]:
        """Put back from ``.stale/`` the outputs (``outputs_of(artifact)``) of a stage served from cache
        that an earlier run's end set aside: missing in place, same bytes in a stale set. Returns
        the relative paths restored (a cache hit then needs no recompute)."""
        restored: list[str] = []
        if not self.stale_dir.is_dir():
            return restored
        for rel, ref in outputs.items():
            dest = self.root / rel
            if dest.exists() or not _safe_rel(rel):
                continue
            for cand in sorted(self.stale_dir.glob(f"*/{rel}")):
                if (
                    cand.is_file()
                    and cand.stat().st_size == ref.get("bytes")
                    and sha256_file(cand) == ref.get("sha256")
                ):
                    dest.parent.mkdir(parents=True, exist_ok=True)
                    os.replace(cand, dest)
                    _remove_empty_parents(cand.parent, self.stale_dir)
                    restored.append(rel)
                    break
        return restored

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[dict[str, Any]]:
        """Time a stage and record 'ok' or 'failed' with the error in run.json."""
        info: dict[str, Any] = {}
        t0 = time.perf_counter()
        try:
            yield info
        except BaseException as e:
            self.record_stage(
                name, "failed", time.perf_counter() - t0, error=f"{type(e).__name__}: {e}", **info
            )
            raise
        self.record_stage(name, "ok", time.perf_counter() - t0, **info)


def _summary_of_run(log: dict[str, Any]) -> dict[str, Any] | None:
    """What ``previous_runs`` keeps of the last run: id, status, times and each stage's status."""
    stages = log.get("stages")
    if not stages and not log.get("status"):
        return None
    status = log.get("status") or "unknown"
    summary: dict[str, Any] = {
        "run_id": log.get("run_id"),
        "status": status,
        "started": log.get("started"),
        "finished": log.get("finished"),
        "stages": {k: (v or {}).get("status") for k, v in (stages or {}).items() if isinstance(v, dict)},
    }
    if status == RUNNING:  # it never recorded an end: killed (kill -9, power loss)
        summary["status"] = INTERRUPTED
        summary["note"] = "ended without recording a status (killed)"
    if log.get("error"):
        summary["error"] = log["error"]
    return summary


def _remove_empty_parents(folder: Path, stop: Path) -> None:
    """Remove ``folder`` and its parents up to ``stop`` (excluded) while they are empty."""
    folder, stop = Path(folder), Path(stop)
    while folder != stop and stop in folder.parents:
        try:
            folder.rmdir()
        except OSError:
            return
        folder = folder.parent


def _prune_stale(stale: Path, keep: set[str]) -> None:
    sets = sorted((d for d in stale.iterdir() if d.is_dir()), key=lambda d: d.stat().st_mtime, reverse=True)
    kept = 0
    for d in sets:
        if d.name in keep or kept < KEEP_STALE_SETS:
            kept += 1
            continue
        shutil.rmtree(d, ignore_errors=True)


def is_leftover(name: str) -> bool:
    """Whether ``name`` is a temporary name our atomic writers create (and a kill leaves behind)."""
    return bool(_LEFTOVER.match(name))


LEFTOVER_MIN_AGE_S = 10.0
"""A temporary name younger than this may be a live write (the service refreshing its claim marker
during the run): left for the next sweep."""


def sweep_leftovers(root: str | Path, min_age_s: float = LEFTOVER_MIN_AGE_S) -> list[Path]:
    """Delete the ``.<name>.<hex>.tmp[.ext]`` / ``.<name>.<hex>.old`` files and folders a killed run left
    anywhere in the run folder tree (not in ``.prefect/`` or ``.stale/``); nothing else is touched.
    Returns what was removed."""
    root = Path(root)
    removed: list[Path] = []
    cutoff = time.time() - min_age_s

    def old_enough(p: Path) -> bool:
        try:
            return p.lstat().st_mtime <= cutoff
        except OSError:
            return False

    for dirpath, dirnames, filenames in os.walk(root):
        here = Path(dirpath)
        if here == root:
            dirnames[:] = [d for d in dirnames if d not in _NOT_SWEPT]
        for d in [d for d in dirnames if is_leftover(d)]:
            dirnames.remove(d)  # never descend into a leftover: it goes whole, or stays whole
            target = here / d
            if not old_enough(target):
                continue
            if target.is_symlink():
                target.unlink()
            else:
                shutil.rmtree(target, ignore_errors=True)
            removed.append(target)
        for f in filenames:
            if is_leftover(f) and old_enough(here / f):
                (here / f).unlink(missing_ok=True)
                removed.append(here / f)
    return removed


def write_json_atomic(path: str | Path, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path; on success it replaces ``path``, on failure ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def read_manifest(folder: str | Path) -> dict[str, list[str]]:
    """The entries bim-align recorded as its own in ``folder`` (``files``: relative file paths written
    by ``atomic_dir``; ``entries``: top-level names made by a ``scratch_dir`` stage)."""
    try:
        data = json.loads((Path(folder) / MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {k: [str(x) for x in v if _safe_rel(str(x))] for k, v in data.items() if isinstance(v, list)}


def _write_manifest(folder: Path, key: str, names: Iterable[str]) -> None:
    write_json_atomic(folder / MANIFEST, {key: sorted(set(names))})


def _safe_rel(rel: str) -> bool:
    p = Path(rel)
    return bool(rel) and not p.is_absolute() and ".." not in p.parts and p.name != MANIFEST


def _files_under(folder: Path) -> tuple[list[str], list[str]]:
    """Relative paths of the files (and of the empty folders) under ``folder``."""
    files, empty = [], []
    for dirpath, dirnames, filenames in os.walk(folder):
        here = Path(dirpath)
        for f in filenames:
            if f != MANIFEST or here != folder:
                files.append((here / f).relative_to(folder).as_posix())
        if not dirnames and not filenames and here != folder:
            empty.append(here.relative_to(folder).as_posix())
    return sorted(files), empty


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary folder for a stage's output folder ``path``; on failure ``path`` is untouched.

    On success each file of the temporary folder replaces its namesake in ``path`` (``os.replace``,
    atomic per file), the files this mechanism wrote into ``path`` before and did not write now are
    removed, and everything else in ``path`` (a file someone put there) is left byte for byte. The
    files written are recorded in ``path``'s hidden manifest; a folder without one (new, or from
    before the manifest existed) has no files of ours to remove.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir()
    try:
        yield tmp
        new, empty = _files_under(tmp)
        if not path.exists():
            _write_manifest(tmp, "files", new)
            os.replace(tmp, path)
            return
        if not path.is_dir():
            raise InputError(f"{path} is a file where bim-align writes a folder; move it away and run again")
        old = set(read_manifest(path).get("files", []))
        # Record the union first: a kill part-way still leaves every file of ours known as ours.
        _write_manifest(path, "files", old | set(new))
        for rel in new:
            dest = path / rel
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / rel, dest)
        for rel in empty:
            (path / rel).mkdir(parents=True, exist_ok=True)
        for rel in sorted(old - set(new)):
            gone = path / rel
            if gone.is_file() or gone.is_symlink():
                gone.unlink()
                _remove_empty_parents(gone.parent, path)
        _write_manifest(path, "files", new)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _remove_entry(p: Path) -> None:
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p)
    elif p.exists() or p.is_symlink():
        p.unlink()


@contextlib.contextmanager
def scratch_dir(path: str | Path, names: Iterable[str] = ()) -> Iterator[Path]:
    """A stage's scratch folder (``work/sfm``): on entry the entries the stage made there last time
    (recorded in the manifest) and the ``names`` it always uses are removed, so nothing stale mixes
    in; anything else is left alone. On exit, success or not, the entries it created are recorded."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    own = set(read_manifest(path).get("entries", [])) | {n for n in names if _safe_rel(n) and "/" not in n}
    for name in sorted(own):
        _remove_entry(path / name)
    before = {e.name for e in path.iterdir()}
    try:
        yield path
    finally:
        created = {e.name for e in path.iterdir()} - before - {MANIFEST}
        _write_manifest(path, "entries", created)
