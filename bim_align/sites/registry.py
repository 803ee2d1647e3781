"""The site registry (each site's BIM, config and upload folder, from YAML or JSON), the marker
file names of uploads and run folders, and how markers are read."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from bim_align.errors import InputError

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
            raise ValueError(
                f"claim_stale_s ({self.claim_stale_s:g} s) must be at least 3 x claim_heartbeat_s "
                f"({self.claim_heartbeat_s:g} s), or a live run's claim could be taken over"
            )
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


def read_marker(path: Path) -> dict[str, Any]:
    """A marker or run document (JSON) as a dict; {} when it is missing or unreadable."""
    try:
        data = json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):  # ValueError: bad JSON, and bytes that are not UTF-8
        return {}
    return data if isinstance(data, dict) else {}


def run_identity(run_dir: Path) -> dict[str, Any]:
    """Which upload (site, survey, version) a run folder belongs to (its ``IDENTITY_MARKER``)."""
    return read_marker(run_dir / IDENTITY_MARKER)


def is_processed(run_dir: str | Path) -> bool:
    return (Path(run_dir) / PROCESSED_MARKER).is_file()
