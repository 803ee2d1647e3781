"""Flows over the site registry: one survey of one site (the upload trigger's target) and the nightly sweep.

A survey is processed only when complete and never twice: the run claims its folder
(``runs/<site>/<survey>/.claimed``, atomic) and marks it ``.processed`` on success. Earlier
surveys' run folders stay; after each survey the site's summary table is refreshed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.runtime import flow_run

from bim_align.errors import InputError, StageError
from bim_align.sites import (
    claim,
    failed_unchanged,
    is_processed,
    load_registry,
    mark_failed,
    mark_processed,
    pending_surveys,
    release,
    safe_name,
    stage_upload,
    summarize_site,
    summary_markdown,
    survey_state,
    write_site_summary,
)
from flows.survey import survey_pipeline


def publish_site_summary(registry: Any, site_id: str) -> Path:
    """``runs/<site>/summary.md`` plus the site's summary artifacts (markdown and table)."""
    path = write_site_summary(registry, site_id)
    rows = summarize_site(registry, site_id)
    create_markdown_artifact(summary_markdown(site_id, rows), key=f"{site_id}-summary",
                             description=f"all surveys of site {site_id}")
    if rows:
        create_table_artifact([{"survey": r.survey, "status": r.status, "processed_at": r.processed_at,
                                "images": r.images, "scale": r.scale,
                                "fine_px": r.rmse_px.get("fine"), "fine_cm": r.rmse_cm.get("fine")} for r in rows],
                              key=f"{site_id}-surveys", description=f"per-survey scale and errors of {site_id}")
    return path


@flow(name="bim-align-site-survey", log_prints=True)
def site_survey_flow(site: str, survey: str, sites_file: str) -> dict[str, Any]:
    """Process one survey of a registered site, if it is complete and not processed yet."""
    logger = get_run_logger()
    registry = load_registry(sites_file)
    s = registry.site(site)
    name = safe_name(survey, "survey")
    state = survey_state(s.survey_root / name, s.survey_root, registry.quiet_s)
    for fname, why in state.refused.items():
        logger.warning("survey %s/%s: not ingesting %s: %s", site, name, fname, why)
    if not state.complete:
        logger.info("survey %s/%s is not complete yet (%s); nothing to do", site, name, state.reason)
        return {"site": site, "survey": name, "status": "incomplete", "reason": state.reason}
    run_dir = registry.run_dir(site, name)
    if is_processed(run_dir):
        return {"site": site, "survey": name, "status": "already processed", "run_dir": str(run_dir)}
    if failed_unchanged(run_dir, state):
        return {"site": site, "survey": name, "status": "failed before on this upload; change it to retry",
                "run_dir": str(run_dir)}
    if not claim(run_dir, registry.claim_stale_s, owner=f"flow-run:{flow_run.get_id()}"):
        return {"site": site, "survey": name, "status": "claimed by another run", "run_dir": str(run_dir)}
    try:
        images_dir, mcap = stage_upload(state, run_dir / "upload")
        overrides = {"bim": {"units": s.bim_units}} if s.bim_units else None
        result = survey_pipeline(
            images=None if mcap else str(images_dir), mcap=str(mcap) if mcap else None,
            bim=[str(b) for b in s.bim], out=str(run_dir), preset=s.preset,
            config_file=str(s.config) if s.config else None,
            correspondences=str(s.correspondences) if s.correspondences else None,
            site=site, overrides=overrides, stop_after=s.stop_after)
    except (InputError, StageError) as e:
        # Deterministic: the same upload would fail again. Not retried until the upload changes.
        mark_failed(run_dir, state, f"{type(e).__name__}: {e}")
        raise
    except BaseException:
        release(run_dir)  # transient: the next trigger or the nightly sweep retries it
        raise
    mark_processed(run_dir, {"flow_run": str(flow_run.get_id()), "images": result["images"],
                             "scale": result["scale"], "refused": state.refused})
    publish_site_summary(registry, site)
    return {"site": site, "survey": name, "status": "processed", "run_dir": str(run_dir), "result": result}


@flow(name="bim-align-nightly", log_prints=True)
def nightly_flow(sites_file: str) -> list[dict[str, Any]]:
    """Process every complete, not-yet-processed survey of every site, one after another."""
    registry = load_registry(sites_file)
    out = []
    for site_id, state in pending_surveys(registry):
        try:
            out.append(site_survey_flow(site=site_id, survey=state.name, sites_file=str(registry.path)))
        except Exception as e:  # one bad survey must not stop the others; its run records why  # noqa: BLE001
            get_run_logger().error("survey %s/%s failed: %s", site_id, state.name, e)
            out.append({"site": site_id, "survey": state.name, "status": "failed", "error": str(e)})
    return out
