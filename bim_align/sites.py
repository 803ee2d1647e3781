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

A survey is *complete* when it holds a ``.complete`` marker, or when none of its accepted files
changed for ``quiet_s`` seconds. It is processed at most once: a run claims it with an atomic
``.claimed`` file in its run folder and leaves a ``.processed`` marker when it succeeds. Uploads
are only read: nothing here deletes, moves or rewrites a user's files.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bim_align.errors import InputError
from bim_align.io.images import IMAGE_SUFFIXES

MCAP_SUFFIXES = {".mcap"}
COMPLETE_MARKER = ".complete"
CLAIM_MARKER = ".claimed"
PROCESSED_MARKER = ".processed"
FAILED_MARKER = ".failed"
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
    quiet_s: float = 300.0
    """A survey without a marker is complete when its files are unchanged this long (seconds)."""
    nightly_cron: str = "0 2 * * *"
    """Cron schedule of the nightly processing of every not-yet-processed survey."""
    claim_stale_s: float = 24 * 3600.0
    """A claim older than this is considered left by a crashed run and may be taken over."""
    sites: dict[str, Site] = Field(default_factory=dict)
    """Site id -> site."""
    path: Path | None = None
    """The registry file this was read from."""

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
    accepted: list[str] = Field(default_factory=list)
    """Image and MCAP files that may be ingested (names relative to the survey folder)."""
    refused: dict[str, str] = Field(default_factory=dict)
    """Name -> why it is not ingested."""
    newest_mtime: float | None = None


def survey_state(survey_dir: str | Path, root: str | Path, quiet_s: float, now: float | None = None) -> SurveyState:
    """Completeness of one survey folder under the upload ``root``."""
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
    newest: float | None = None
    marker = False
    for p in sorted(d.iterdir()) if d.is_dir() else []:
        if p.name.startswith(".") and p.name != COMPLETE_MARKER:
            continue  # partial-upload temp files (.foo.jpg.part) and OS clutter
        why = classify_upload(root, p)
        if why is not None:
            refused[p.name] = why
            continue
        if p.name == COMPLETE_MARKER:
            marker = True
            continue
        accepted.append(p.name)
        m = p.stat().st_mtime
        newest = m if newest is None else max(newest, m)
    if not accepted:
        return SurveyState(name=d.name, path=str(d), complete=False, reason="no image or MCAP files yet",
                           refused=refused)
    if marker:
        complete, reason = True, f"{COMPLETE_MARKER} marker present"
    elif newest is not None and now - newest >= quiet_s:
        complete, reason = True, f"files unchanged for {now - newest:.0f} s (quiet time {quiet_s:.0f} s)"
    else:
        complete, reason = False, f"files changed {now - (newest or now):.0f} s ago (quiet time {quiet_s:.0f} s)"
    return SurveyState(name=d.name, path=str(d), complete=complete, reason=reason, accepted=accepted,
                       refused=refused, newest_mtime=newest)


def list_surveys(site: Site, quiet_s: float, now: float | None = None) -> list[SurveyState]:
    """Every survey folder of a site, with its completeness."""
    root = site.survey_root
    if not root.is_dir():
        return []
    return [survey_state(p, root, quiet_s, now) for p in sorted(root.iterdir())
            if (p.is_dir() or p.is_symlink()) and not p.name.startswith(".")]


def stage_upload(state: SurveyState, dest: str | Path) -> tuple[Path, Path | None]:
    """Give the run its own view of the accepted files: (image folder, MCAP file or None).

    Files are hard-linked (copied across file systems) into ``dest``; the upload itself is never
    touched, and refused files (symlinks, other types) never reach the pipeline.
    """
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    src_dir = Path(state.path)
    mcaps = [n for n in state.accepted if Path(n).suffix.lower() in MCAP_SUFFIXES]
    images = [n for n in state.accepted if n not in mcaps]
    for name in images + mcaps:
        src, dst = src_dir / name, dest / name
        if dst.exists():
            continue
        try:
            os.link(src, dst, follow_symlinks=False)
        except OSError:
            shutil.copy2(src, dst, follow_symlinks=False)
    if images:
        return dest, None
    if len(mcaps) > 1:
        raise InputError(f"survey {src_dir} holds {len(mcaps)} MCAP files and no images; upload one log per survey")
    return dest, (dest / mcaps[0]) if mcaps else None


# --- processed once -------------------------------------------------------------------------------


def is_processed(run_dir: str | Path) -> bool:
    return (Path(run_dir) / PROCESSED_MARKER).is_file()


def claim(run_dir: str | Path, stale_s: float = 24 * 3600.0, owner: str | None = None) -> bool:
    """Atomically claim a survey's run folder; False when it is processed or another run holds it."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    if is_processed(d):
        return False
    marker = d / CLAIM_MARKER
    info = json.dumps({"owner": owner or f"{socket.gethostname()}:{os.getpid()}",
                       "at": datetime.now(timezone.utc).isoformat(), "t": time.time()})
    for _ in range(2):
        try:
            fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                held = json.loads(marker.read_text()).get("t", 0.0)
            except (OSError, ValueError):
                held = marker.stat().st_mtime if marker.exists() else 0.0
            if time.time() - float(held) < stale_s:
                return False
            marker.unlink(missing_ok=True)  # a crashed run's claim: take it over
            continue
        with os.fdopen(fd, "w") as f:
            f.write(info)
        return True
    return False


def release(run_dir: str | Path) -> None:
    (Path(run_dir) / CLAIM_MARKER).unlink(missing_ok=True)


def mark_processed(run_dir: str | Path, info: dict[str, Any]) -> None:
    d = Path(run_dir)
    tmp = d / f".{PROCESSED_MARKER}.tmp"
    tmp.write_text(json.dumps({"at": datetime.now(timezone.utc).isoformat(), **info}, indent=2, default=str))
    os.replace(tmp, d / PROCESSED_MARKER)
    release(d)


def upload_fingerprint(state: SurveyState) -> str:
    """Names, sizes and modification times of a survey's accepted files: changes when the upload does."""
    import hashlib

    h = hashlib.sha256()
    for name in state.accepted:
        st = (Path(state.path) / name).stat()
        h.update(f"{name}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def mark_failed(run_dir: str | Path, state: SurveyState, error: str) -> None:
    """Remember that this upload failed for a reason retrying cannot fix (bad input)."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    (d / FAILED_MARKER).write_text(json.dumps({"at": datetime.now(timezone.utc).isoformat(), "error": error,
                                               "upload": upload_fingerprint(state)}, indent=2))
    release(d)


def failed_unchanged(run_dir: str | Path, state: SurveyState) -> bool:
    """True when the upload failed deterministically before and has not changed since."""
    p = Path(run_dir) / FAILED_MARKER
    if not p.is_file():
        return False
    try:
        return json.loads(p.read_text()).get("upload") == upload_fingerprint(state)
    except (OSError, ValueError):
        return False


def pending_surveys(registry: SiteRegistry, now: float | None = None) -> list[tuple[str, SurveyState]]:
    """(site id, survey) for every complete survey not processed yet, across all sites.

    A survey whose run failed on bad input is left out until its upload changes."""
    out = []
    for sid, site in sorted(registry.sites.items()):
        for st in list_surveys(site, registry.quiet_s, now):
            d = registry.run_dir(sid, st.name)
            if st.complete and not is_processed(d) and not failed_unchanged(d, st):
                out.append((sid, st))
    return out


# --- history across a site's surveys --------------------------------------------------------------


class SurveySummary(BaseModel):
    model_config = ConfigDict(extra="forbid")
    survey: str
    status: str
    """'processed', 'running', 'failed', 'pending'."""
    processed_at: str | None = None
    images: int | None = None
    scale: float | None = None
    stages: dict[str, str] = Field(default_factory=dict)
    """Stage -> status from run.json."""
    rmse_px: dict[str, float] = Field(default_factory=dict)
    """Stage -> mean 2D RMSE (px), when metrics exist."""
    rmse_cm: dict[str, float] = Field(default_factory=dict)
    """Stage -> mean 3D RMSE (cm), when metrics exist."""


def _read_json(p: Path) -> dict[str, Any]:
    try:
        return json.loads(p.read_text()) if p.is_file() else {}
    except (OSError, json.JSONDecodeError):
        return {}


def summarize_site(registry: SiteRegistry, site_id: str) -> list[SurveySummary]:
    """One row per survey run folder of the site (earlier results stay; this reads them all)."""
    site_dir = registry.site_dir(site_id)
    rows: list[SurveySummary] = []
    for d in sorted(p for p in site_dir.iterdir() if p.is_dir() and not p.name.startswith(".")) \
            if site_dir.is_dir() else []:
        log = _read_json(d / "run.json")
        stages = {k: str(v.get("status")) for k, v in (log.get("stages") or {}).items()}
        done = _read_json(d / PROCESSED_MARKER)
        if done:
            status = "processed"
        elif any(s == "failed" for s in stages.values()):
            status = "failed"
        elif (d / CLAIM_MARKER).exists():
            status = "running"
        else:
            status = "pending"
        align = _read_json(d / "alignment.json")
        metrics = _read_json(d / "metrics.json")
        survey = _read_json(d / "survey.json")
        px, cm = {}, {}
        for stage, m in (metrics.get("stages") or {}).items():
            if isinstance(m, dict):
                if "mean" in (m.get("rmse_px") or {}):
                    px[stage] = float(m["rmse_px"]["mean"])
                if "mean" in (m.get("rmse_cm") or {}):
                    cm[stage] = float(m["rmse_cm"]["mean"])
        rows.append(SurveySummary(
            survey=d.name, status=status, processed_at=done.get("at"),
            images=len(survey["images"]) if isinstance(survey.get("images"), list) else None,
            scale=float(align["scale"]) if "scale" in align else None, stages=stages, rmse_px=px, rmse_cm=cm))
    return rows


def summary_markdown(site_id: str, rows: list[SurveySummary]) -> str:
    """A table of a site's surveys: status, images, scale and the final stage's errors."""
    lines = [f"# Site {site_id}: {len(rows)} survey(s)", "",
             "| survey | status | processed | images | scale | final stage | 2D RMSE (px) | 3D RMSE (cm) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        final = next((s for s in ("fine", "coarse", "icp", "init") if s in r.rmse_px), None)
        px = f"{r.rmse_px[final]:.2f}" if final else "-"
        cm = f"{r.rmse_cm[final]:.2f}" if final and final in r.rmse_cm else "-"
        scale = f"{r.scale:.6g}" if r.scale is not None else "-"
        lines.append(f"| {r.survey} | {r.status} | {r.processed_at or '-'} | {r.images if r.images is not None else '-'}"
                     f" | {scale} | {final or '-'} | {px} | {cm} |")
    return "\n".join(lines) + "\n"


def write_site_summary(registry: SiteRegistry, site_id: str) -> Path:
    """``runs/<site>/summary.md`` and ``summary.json``; returns the markdown path."""
    rows = summarize_site(registry, site_id)
    d = registry.site_dir(site_id)
    d.mkdir(parents=True, exist_ok=True)
    (d / "summary.json").write_text(json.dumps([r.model_dump(mode="json") for r in rows], indent=2))
    md = d / "summary.md"
    md.write_text(summary_markdown(site_id, rows))
    return md
