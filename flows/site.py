"""Flows over the site registry: one survey of one site (the upload trigger's target) and the nightly sweep.

Each version of an upload is processed exactly once: the run claims its folder
(``runs/<site>/<survey>/.claimed``, under an flock, kept fresh by a heartbeat process), rebuilds
``upload/`` from the upload, and marks ``.processed`` with the upload's fingerprint on success.
An upload that changes afterwards is processed as a new version (``<survey>-v2``, ...); earlier
versions' folders stay. After each survey the site's summary table is refreshed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.runtime import flow_run

from bim_align.errors import InputError, StageError
from bim_align.run_folder import RunFolder
from bim_align.sites import (
    ClaimLostError,
    SurveyState,
    UploadChangedError,
    claim,
    load_registry,
    mark_failed,
    mark_processed,
    pending_surveys,
    plan_survey,
    record_attempt,
    safe_name,
    stage_upload,
    summarize_site,
    summary_markdown,
    survey_state,
    upload_fingerprint,
    write_site_summary,
)
from flows.history import publish_site_progress
from flows.survey import DEFAULT_TIMEOUTS_S, survey_pipeline
from tasks.runtime import retry_delays

# Failures that repeat on the same input: the survey is marked failed and left alone until its
# inputs change. A native crash that repeated on the same input is tasks.runtime.DeterministicCrashError,
# a StageError. Anything else may be transient: released, retried up to the registry's max_attempts.
DETERMINISTIC = (InputError, StageError)
# Slack over the stage timeouts for the flow's own work (staging, Prefect API calls, the report).
_RUN_SLACK_S = 3600.0


def run_limit_s(timeouts: dict[str, float] | None = None) -> float:
    """An upper bound on one survey run: every stage at its timeout, with all of its retries.

    Recorded in the claim as a deadline, a backstop behind the heartbeat for a run that hangs alive."""
    t = {**DEFAULT_TIMEOUTS_S, **(timeouts or {})}
    return sum(t.values()) * (1 + len(retry_delays())) + _RUN_SLACK_S


def _note_upload(run_dir: Path, note: dict[str, Any]) -> None:
    """Record the upload (and a quiet-time warning) in run.json once the run has written it: a folder
    whose run.json bim-align did not start is refused by the survey flow's run-folder check."""
    run = RunFolder(run_dir)
    if run.run_json.is_file():
        run.note(upload=note)


def _upload_note(state: SurveyState, version: int, survey: str) -> dict[str, Any]:
    note: dict[str, Any] = {
        "survey": survey,
        "version": version,
        "path": state.path,
        "completeness": state.completeness,
        "fingerprint": upload_fingerprint(state),
        "files": len(state.accepted),
        "refused": state.refused,
    }
    if state.completeness == "quiet_time":
        note["warning"] = state.reason
    return note


def publish_site_summary(registry: Any, site_id: str) -> Path:
    """``runs/<site>/summary.md`` plus the site's summary artifacts (markdown and table)."""
    path = write_site_summary(registry, site_id)
    rows = summarize_site(registry, site_id)
    create_markdown_artifact(
        summary_markdown(site_id, rows),
        key=f"{site_id}-summary",
        description=f"all surveys of site {site_id}",
    )
    if rows:
        create_table_artifact(
            [
                {
                    "survey": r.survey,
                    "status": r.status,
                    "processed_at": r.processed_at,
                    "images": r.images,
                    "scale": r.scale,
                    "fine_px": r.rmse_px.get("fine"),
                    "fine_cm": r.rmse_cm.get("fine"),
                }
                for r in rows
            ],
            key=f"{site_id}-surveys",
            description=f"per-survey scale and errors of {site_id}",
        )
    publish_site_progress(site_id, rows)
    return path


@flow(name="bim-align-site-survey", log_prints=True)
def site_survey_flow(site: str, survey: str, sites_file: str) -> dict[str, Any]:
    """Process one survey of a registered site, if it is complete and its current version is not processed."""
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
    plan = plan_survey(registry, site, state)
    run_dir = plan.run_dir
    out = {"site": site, "survey": name, "version": plan.version, "run_dir": str(run_dir)}
    if plan.action == "processed":
        return {**out, "status": "already processed"}
    if plan.action == "failed":
        return {**out, "status": "failed before on this upload; change it to retry", "reason": plan.reason}
    if plan.action == "conflict":
        logger.error("survey %s/%s: %s", site, name, plan.reason)
        return {**out, "status": "conflict", "reason": plan.reason}
    held = claim(
        run_dir,
        registry.claim_stale_s,
        owner=f"flow-run:{flow_run.get_id()}",
        deadline_s=run_limit_s(),
        identity={"site": site, "survey": name, "version": plan.version},
    )
    if held is None:
        return {**out, "status": "claimed by another run"}
    if state.completeness == "quiet_time":
        logger.warning("survey %s/%s: %s", site, name, state.reason)
    if plan.version > 1:
        logger.info(
            "survey %s/%s: %s; processing it as version %d in %s",
            site,
            name,
            plan.reason,
            plan.version,
            run_dir,
        )
    note = _upload_note(state, plan.version, name)
    try:
        held.start_heartbeat(registry.claim_heartbeat_s)
        _note_upload(run_dir, note)  # a folder run before: the note is there while this run goes
        images_dir, mcap = stage_upload(state, run_dir / "upload")
        overrides = {"bim": {"units": s.bim_units}} if s.bim_units else None
        result = survey_pipeline(
            images=None if mcap else str(images_dir),
            mcap=str(mcap) if mcap else None,
            bim=[str(b) for b in s.bim],
            out=str(run_dir),
            preset=s.preset,
            config_file=str(s.config) if s.config else None,
            correspondences=str(s.correspondences) if s.correspondences else None,
            site=site,
            overrides=overrides,
            stop_after=s.stop_after,
            run_notes={"upload": note},
        )
        mark_processed(
            run_dir,
            {
                "flow_run": str(flow_run.get_id()),
                "images": result["images"],
                "scale": result["scale"],
                "refused": state.refused,
                "site": site,
                "survey": name,
                "version": plan.version,
            },
            state=state,
            claim=held,
        )
    except UploadChangedError as e:
        held.release()  # not a failure: the upload is still moving; the next trigger sees it settled
        logger.warning("survey %s/%s: %s; left for the next trigger", site, name, e)
        return {**out, "status": "incomplete", "reason": str(e)}
    except ClaimLostError:
        raise  # another run owns the folder now: leave its claim alone
    except DETERMINISTIC as e:
        # The same inputs would fail again: not retried until the upload, BIM or config changes.
        _note_upload(run_dir, note)
        mark_failed(run_dir, state, f"{type(e).__name__}: {e}", site=s, claim=held)
        raise
    except Exception as e:
        _note_upload(run_dir, note)
        n = record_attempt(run_dir, s, state, f"{type(e).__name__}: {e}")
        if n >= registry.max_attempts:
            logger.error("survey %s/%s failed %d times on the same inputs; marking it failed", site, name, n)
            mark_failed(
                run_dir,
                state,
                f"failed {n} times on the same inputs; last: {type(e).__name__}: {e}",
                site=s,
                claim=held,
            )
        else:
            held.release()  # maybe transient: the next trigger or the nightly sweep retries it
        raise
    except BaseException:
        held.release()  # cancelled or interrupted: not the upload's fault
        raise
    finally:
        held.stop_heartbeat()
    now = survey_state(s.survey_root / name, s.survey_root, registry.quiet_s)
    if upload_fingerprint(now) != plan.upload:
        logger.warning(
            "survey %s/%s changed while it was processed; the changed upload will be processed as version %d",
            site,
            name,
            plan.version + 1,
        )
    publish_site_summary(registry, site)
    return {
        **out,
        "status": "processed",
        "result": result,
        "completeness": state.completeness,
        "warning": note.get("warning"),
    }


# The deployment of site_survey_flow that the nightly sweep fans out to (flows/serve.py, deployments/prefect.yaml).
SURVEY_DEPLOYMENT = "bim-align-site-survey/on-upload"


def registered_deployment(name: str) -> Any | None:
    """The deployment ``<flow>/<deployment>`` on the Prefect API in use, or None when it is not registered
    (local use: the ephemeral API has no deployments)."""
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            return client.read_deployment_by_name(name)
        except ObjectNotFound:
            return None


def submit_survey_run(deployment: str, site_id: str, survey: str, sites_file: str) -> dict[str, Any]:
    """One survey as a run of ``deployment`` (``run_deployment`` with ``timeout=0``: submitted, not
    awaited), a child of the calling flow run in the UI; any worker of the deployment's pool takes it."""
    from prefect.deployments import run_deployment

    parent = flow_run.get_id()
    run = run_deployment(
        deployment,
        parameters={"site": site_id, "survey": survey, "sites_file": sites_file},
        timeout=0,
        as_subflow=True,
        tags=["bim-align", "nightly"],
        # a retried nightly run submits each survey once
        idempotency_key=f"nightly-{parent}-{site_id}-{survey}" if parent else None,
    )
    return {
        "site": site_id,
        "survey": survey,
        "status": "submitted",
        "flow_run_id": str(run.id),
        "flow_run_name": run.name,
        "deployment": deployment,
    }


@flow(name="bim-align-nightly", log_prints=True)
def nightly_flow(sites_file: str, deployment: str | None = SURVEY_DEPLOYMENT) -> list[dict[str, Any]]:
    """Process every complete, not-yet-processed survey of every site.

    With ``deployment`` registered, each survey becomes its own run of it (``submit_survey_run``), so
    the workers of its pool share the surveys and this run ends once all are submitted; the survey
    runs record their outcome in their run folders and the site summaries. Without it (no server,
    nothing deployed, or ``deployment=None``): one after another in this process."""
    registry = load_registry(sites_file)
    pending = list(pending_surveys(registry))
    logger = get_run_logger()
    if pending and deployment and registered_deployment(deployment) is not None:
        logger.info("nightly: %d survey(s) submitted as runs of %s", len(pending), deployment)
        return [
            submit_survey_run(deployment, site_id, state.name, str(registry.path))
            for site_id, state in pending
        ]
    if pending and deployment:
        logger.info(
            "nightly: deployment %s is not registered; processing %d survey(s) in this process",
            deployment,
            len(pending),
        )
    out = []
    for site_id, state in pending:
        try:
            out.append(site_survey_flow(site=site_id, survey=state.name, sites_file=str(registry.path)))
        except Exception as e:  # one bad survey must not stop the others; its run records why  # noqa: BLE001
            logger.error("survey %s/%s failed: %s", site_id, state.name, e)
            out.append({"site": site_id, "survey": state.name, "status": "failed", "error": str(e)})
    return out
