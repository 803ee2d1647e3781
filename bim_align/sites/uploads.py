"""What an upload may contain, when a survey is complete, and staging it for a run (uploads are only read)."""

from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from bim_align.errors import BimAlignError, InputError
from bim_align.io.images import IMAGE_SUFFIXES
from bim_align.sites.registry import COMPLETE_MARKER, MCAP_SUFFIXES, Site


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


def survey_state(
    survey_dir: str | Path, root: str | Path, quiet_s: float, now: float | None = None
) -> SurveyState:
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
        return SurveyState(
            name=d.name,
            path=str(d),
            complete=False,
            reason="no image or MCAP files yet",
            refused=refused,
            newest_mtime=newest,
        )
    age = now - (newest if newest is not None else now)
    completeness: Literal["marker", "quiet_time"] | None = None
    if marker:
        complete, completeness, reason = True, "marker", f"{COMPLETE_MARKER} marker present"
    elif age >= quiet_s:
        complete, completeness = True, "quiet_time"
        reason = (
            f"no {COMPLETE_MARKER} marker: nothing changed for {age:.0f} s (quiet time {quiet_s:.0f} s), "
            f"so taken as complete; if the upload resumes, the changed upload is processed again as a "
            f"new version. Upload tools should write {COMPLETE_MARKER} when done"
        )
    else:
        complete = False
        what = "the folder" if newest_name == d.name else newest_name
        reason = f"files changed {age:.0f} s ago ({what}; quiet time {quiet_s:.0f} s)"
    return SurveyState(
        name=d.name,
        path=str(d),
        complete=complete,
        reason=reason,
        completeness=completeness,
        accepted=accepted,
        refused=refused,
        stats=stats,
        newest_mtime=newest,
    )


def list_surveys(site: Site, quiet_s: float, now: float | None = None) -> list[SurveyState]:
    """Every survey folder of a site, with its completeness."""
    root = site.survey_root
    if not root.is_dir():
        return []
    return [
        survey_state(p, root, quiet_s, now)
        for p in sorted(root.iterdir())
        if (p.is_dir() or p.is_symlink()) and not p.name.startswith(".")
    ]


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
        raise InputError(
            f"survey {src_dir} holds {len(mcaps)} MCAP files and no images; upload one log per survey"
        )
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
