"""Which run folder an upload goes to (versions ``<survey>-v2``, ``-v3``, ...) and which surveys are pending."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict

from bim_align.sites.claims import claim_is_stale
from bim_align.sites.fingerprints import upload_fingerprint
from bim_align.sites.processed import failed_unchanged, processed_fingerprint
from bim_align.sites.registry import CLAIM_MARKER, FAILED_MARKER, SiteRegistry, is_processed, run_identity
from bim_align.sites.uploads import SurveyState, list_surveys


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


def plan_survey(
    registry: SiteRegistry, site_id: str, state: SurveyState, now: float | None = None
) -> SurveyPlan:
    """Where and whether to process a complete upload: a new version when it changed after processing.

    Reads only (the watcher may see the run folders read-only)."""
    site = registry.site(site_id)
    base = registry.run_dir(site_id, state.name)
    fp = upload_fingerprint(state)

    def plan(version: int, d: Path, action: str, reason: str) -> SurveyPlan:
        return SurveyPlan.model_validate(
            {
                "site": site_id,
                "survey": state.name,
                "version": version,
                "run_dir": d,
                "action": action,
                "reason": reason,
                "upload": fp,
            }
        )

    version, latest = 1, None
    while True:
        d = version_dir(base, version)
        ident = run_identity(d)
        if ident and (ident.get("site"), ident.get("survey")) != (site_id, state.name):
            if version == 1:
                return plan(
                    version,
                    d,
                    "conflict",
                    f"run folder {d} belongs to {ident.get('site')}/{ident.get('survey')} "
                    f"version {ident.get('version')}; rename the upload folder {state.path}",
                )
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
        return plan(
            version,
            d,
            "failed",
            f"failed before on these inputs ({d / FAILED_MARKER}); "
            "change the upload, the site's BIM or config to retry",
        )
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
