"""Processed once per upload version: the ``.processed``, ``.failed`` and ``.attempts`` markers."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bim_align.run_folder import write_json_atomic
from bim_align.sites.claims import Claim, release
from bim_align.sites.fingerprints import inputs_fingerprint, upload_files, upload_fingerprint
from bim_align.sites.registry import ATTEMPTS_MARKER, FAILED_MARKER, PROCESSED_MARKER, Site, read_marker
from bim_align.sites.uploads import ClaimLostError, SurveyState


def _finish(d: Path, claim_: Claim | None) -> None:
    if claim_ is not None:
        claim_.release()
    else:
        release(d)


def _check_owned(claim_: Claim | None) -> None:
    if claim_ is not None and not claim_.owned():
        claim_.stop_heartbeat()
        raise ClaimLostError(
            f"run folder {claim_.run_dir}: the claim was taken over by another run "
            f"(this run's heartbeat went stale); its result is not marked"
        )


def mark_processed(
    run_dir: str | Path, info: dict[str, Any], state: SurveyState | None = None, claim: Claim | None = None
) -> None:
    """Write ``.processed`` (with the upload's fingerprint and files when ``state`` is given) and release.

    With ``claim``, refuses (ClaimLostError) when the claim is no longer this run's."""
    d = Path(run_dir)
    _check_owned(claim)
    data: dict[str, Any] = {"at": datetime.now(UTC).isoformat(), **info}
    if state is not None:
        data.update(
            upload=upload_fingerprint(state), files=upload_files(state), completeness=state.completeness
        )
    prior = read_marker(d / FAILED_MARKER)
    if prior:
        data["earlier_failure"] = prior
    write_json_atomic(d / PROCESSED_MARKER, data)
    (d / FAILED_MARKER).unlink(missing_ok=True)
    (d / ATTEMPTS_MARKER).unlink(missing_ok=True)
    _finish(d, claim)


def processed_fingerprint(run_dir: str | Path) -> str | None:
    """The upload fingerprint recorded in ``.processed`` (None for markers written before fingerprints)."""
    fp = read_marker(Path(run_dir) / PROCESSED_MARKER).get("upload")
    return fp if isinstance(fp, str) else None


def mark_failed(
    run_dir: str | Path, state: SurveyState, error: str, site: Site | None = None, claim: Claim | None = None
) -> None:
    """Remember that this upload failed for a reason retrying cannot fix, and release the claim.

    Not retried until the upload (or, with ``site``, the site's BIM/config or bim-align) changes."""
    d = Path(run_dir)
    d.mkdir(parents=True, exist_ok=True)
    _check_owned(claim)  # a taken-over run must not mark the new owner's folder
    data: dict[str, Any] = {
        "at": datetime.now(UTC).isoformat(),
        "error": error,
        "upload": upload_fingerprint(state),
    }
    if site is not None:
        data["inputs"] = inputs_fingerprint(site, state)
    write_json_atomic(d / FAILED_MARKER, data)
    (d / ATTEMPTS_MARKER).unlink(missing_ok=True)
    _finish(d, claim)


def failed_unchanged(run_dir: str | Path, state: SurveyState, site: Site | None = None) -> bool:
    """True when the upload failed deterministically before and nothing it depends on changed since."""
    data = read_marker(Path(run_dir) / FAILED_MARKER)
    if not data:
        return False
    if site is not None and "inputs" in data:
        return data["inputs"] == inputs_fingerprint(site, state)
    return data.get("upload") == upload_fingerprint(state)


def record_attempt(run_dir: str | Path, site: Site, state: SurveyState, error: str) -> int:
    """Count a failure that may be transient on these inputs; returns how many there were in a row."""
    d = Path(run_dir)
    fp = inputs_fingerprint(site, state)
    data = read_marker(d / ATTEMPTS_MARKER)
    if data.get("inputs") != fp:
        data = {"inputs": fp, "errors": []}
    data["errors"] = [*data.get("errors", []), {"at": datetime.now(UTC).isoformat(), "error": error}][-5:]
    data["count"] = int(data.get("count", 0)) + 1
    write_json_atomic(d / ATTEMPTS_MARKER, data)
    return data["count"]
