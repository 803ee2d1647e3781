"""The survey flow: photos (or an MCAP log) + BIM -> aligned BIM, metrics and report, as Prefect tasks.

The stages, their order, inputs and outputs are the stage table's (``bim_align.pipeline.STAGES``):
survey -> (validate inputs and model files early) -> sfm -> dense -> building -> load-bim ->
initial-alignment -> [icp] -> m0-and-depth -> coarse-alignment -> refined-masks -> fine-alignment ->
aligned-bim -> progress -> [metrics, with correspondences] -> report. ``_run_stages`` runs each as
its task (``tasks.stages.TASKS``) with the inputs the table binds; a stage left out (its ``when`` is
false, ``stop_after`` came before it) is named with the reason in ``run.json`` ``not_run``.
The per-image stages (m0+depth, refined masks) are mapped over batches of images on the task runner
the config's ``service`` names (``tasks/runners.py``: threads, or a Dask cluster; docs/SCALING.md).

With no Prefect server configured the flow uses Prefect's ephemeral local API; PREFECT_HOME and
the task result store default to the run folder (``.prefect/``) so a run folder is self-contained
and a re-run over the same inputs is served from cache.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from bim_align.sites import slug

# Prefect reads these when it is first imported: keep the ephemeral API's state out of $HOME and
# telemetry off unless the user configured otherwise.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
# The ephemeral API's 20 s start-up limit is too short on a loaded two-core machine.
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "180")

from prefect import flow, get_run_logger
from prefect.exceptions import TerminationSignal
from prefect.runtime import flow_run

from bim_align.artifacts import Artifact
from bim_align.console import current_display
from bim_align.errors import InputError
from bim_align.pipeline import (
    DEFAULT_TIMEOUTS_S,
    ISOLATED,
    STAGE_NAMES,
    STAGES,
    SURVEY_FROM_MCAP,
    Stage,
    bind,
    not_run_reason,
    source_value,
    stages_from,
)
from bim_align.run_folder import FAILED, INTERRUPTED, OK, RunFolder, outputs_of
from bim_align.scaleout import image_batches
from flows.history import FlowProgress, artifact_key, publish_run
from tasks import stages as T
from tasks.results import result_storage_for
from tasks.runners import map_states
from tasks.runtime import record_outputs, retry_delays, stale_outputs

STAGE_ORDER = STAGE_NAMES  # the stage table's order (bim_align.pipeline), named as the flow always named it


def result_storage(run: RunFolder | str | Path) -> Any:
    """Where task results (and so cache records) live: ``BIM_ALIGN_RESULT_STORAGE`` (a Prefect
    storage block slug, e.g. ``s3-bucket/bim-align``) or ``<run>/.prefect/results`` (created 0700).
    Results are JSON, and the cache key function sets aside any record bim-align did not write
    before Prefect reads it (``tasks.results``), so a planted file cannot run code."""
    return result_storage_for(run, os.environ.get("BIM_ALIGN_RESULT_STORAGE"))


def resolve_device(device: str) -> str:
    if device != "auto":
        return device
    try:
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    except ImportError:  # pragma: no cover
        return "cpu"


def validate_inputs(
    bim: list[str],
    correspondences: str | None,
    cfg: Any,
    images: str | None = None,
    mcap: str | None = None,
    mcap_options: dict[str, Any] | None = None,
) -> Any:
    """Fail in seconds, not after SfM: ``bim_align.preflight`` over every input; its warnings are logged.

    Returns the ``PreflightReport``."""
    from bim_align.preflight import preflight

    report = preflight(
        bim, cfg, images=images, mcap=mcap, correspondences=correspondences, mcap_options=mcap_options
    )
    try:
        logger = get_run_logger()
    except Exception:  # noqa: BLE001 - called outside a flow run (tests, tools): log to the module logger
        import logging

        logger = logging.getLogger(__name__)
    for w in report.warnings:
        logger.warning("input: %s", w)
    return report


class _Pipeline:
    """Runs stage tasks with the run's storage and timeouts; records status and wall time in run.json."""

    def __init__(
        self,
        run: RunFolder,
        key: str,
        timeouts: dict[str, float],
        isolate: bool,
        stop_after: str | None,
        rerun: tuple[str, ...] = (),
    ):
        self.run = run
        self.key = key
        self.timeouts = timeouts
        self.isolate = isolate
        self.stop_after = stop_after
        self.rerun = frozenset(rerun)
        self.storage = result_storage(run)
        self.stages: dict[str, dict[str, Any]] = {}
        self.not_run: dict[str, str] = {}
        self.stopped = False
        self.logger = get_run_logger()
        self.progress: FlowProgress | None = None
        self.display = current_display()

    def options(self, name: str) -> dict[str, Any]:
        """Task options: the run's result storage and retry delays, the stage's timeout (a subprocess stage
        enforces its own), and a recompute instead of a cache hit for a stage asked to run again."""
        opts: dict[str, Any] = {"result_storage": self.storage, "retry_delay_seconds": retry_delays()}
        if name not in ISOLATED or not self.isolate:
            opts["timeout_seconds"] = self.timeouts.get(name)
        if name in self.rerun:
            opts["refresh_cache"] = True
        return opts

    def leave_out(self, name: str, reason: str) -> None:
        """Stage ``name`` does not run in this run: say why (``run.json`` ``not_run``, the console)."""
        self.not_run[name] = reason
        self.display.stage_not_run(name, reason)

    def run_stage(self, s: Stage, slots: dict[str, Any], cfg: Any, ctx: dict[str, Any]) -> Any:
        """Stage ``s`` as its task (``tasks.stages.TASKS``), with its inputs bound from the stage table."""
        kwargs = {**bind(s, slots, cfg, ctx), **{k: ctx.get(k) for k in s.task_only}}
        if not s.mapped:
            return self.call(s.name, T.TASKS[s.task_name], **kwargs)
        merge = {k: v for k, v in bind(s, slots, cfg, ctx, s.merge_inputs).items() if k != "run"}
        return self.call_mapped(
            s.name,
            T.TASKS[f"{s.name}-batch"],
            T.TASKS[s.name],
            cfg.service,
            stage_batches(s, slots, cfg),
            merge=merge,
            **kwargs,
        )

    def _failed(self, name: str, state: Any, wall: float) -> BaseException:
        """Record stage ``name`` as failed in run.json; the exception to raise."""
        exc = state.result(raise_on_failure=False)
        self.stages[name] = {"status": "failed", "wall_s": wall, "error": f"{type(exc).__name__}: {exc}"}
        self.display.stage_done(name, "failed", wall)
        self.run.record_stage(
            name, "failed", wall, error=f"{type(exc).__name__}: {exc}", task_state=state.name
        )
        return (
            exc
            if isinstance(exc, BaseException)
            else RuntimeError(f"stage {name} ended in state {state.name}")
        )

    def call_mapped(
        self,
        name: str,
        batch_task: Any,
        merge_task: Any,
        service: Any,
        batches: list[list[str]],
        merge: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        """Stage ``name`` as ``batch_task`` mapped over ``batches`` (its ``names`` argument) on the task
        runner ``service`` (``ServiceConfig``) names, then ``merge_task(batches=<results>, run=..., **merge)``;
        run.json records it as one stage, "cached" only when every batch and the merge were."""
        t0 = time.perf_counter()
        configured = batch_task.with_options(**self.options(name))
        states = map_states(configured, service, {"names": batches}, kwargs)
        stale = [
            i
            for i, st in enumerate(states)
            if st.name == "Cached" and stale_outputs(name, st.result(), STAGE_ORDER)
        ]
        if stale:  # as in call(): a cached batch whose files changed since is computed again
            self.logger.warning(
                "cached %s batches %s: their files are no longer as recorded; recomputing", name, stale
            )
            again = map_states(
                configured.with_options(refresh_cache=True),
                service,
                {"names": [batches[i] for i in stale]},
                kwargs,
            )
            for i, st in zip(stale, again):
                states[i] = st
        for st in states:
            if not st.is_completed():
                raise self._failed(name, st, time.perf_counter() - t0)
        results = [st.result() for st in states]
        for r in results:
            record_outputs(name, r, STAGE_ORDER)
        mapped = {
            "runner": service.task_runner,
            "batches": len(batches),
            "cached_batches": sum(st.name == "Cached" for st in states),
        }
        return self.call(
            name, merge_task, started=t0, mapped=mapped, batches=results, run=self.run, **(merge or {})
        )

    def call(
        self,
        name: str,
        task: Any,
        *,
        started: float | None = None,
        mapped: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> Any:
        if name in ISOLATED:
            kwargs.update(isolate=self.isolate, timeout_s=self.timeouts.get(name))
        configured = task.with_options(**self.options(name))
        t0 = time.perf_counter() if started is None else started
        state = configured(**kwargs, return_state=True)
        cached = state.name == "Cached" and (mapped is None or mapped["cached_batches"] == mapped["batches"])
        if state.is_completed():
            stale = stale_outputs(name, state.result(), STAGE_ORDER) if cached else {}
            if stale:
                # The cache points at outputs deleted or rewritten since (e.g. by a run with other
                # inputs in this folder): compute them again rather than serve them.
                self.logger.warning(
                    "cached %s result: %s no longer as recorded; recomputing",
                    name,
                    ", ".join(f"{k} {why}" for k, why in sorted(stale.items())),
                )
                state = configured.with_options(refresh_cache=True)(**kwargs, return_state=True)
                cached = False
            if state.is_completed():
                record_outputs(name, state.result(), STAGE_ORDER)
        wall = time.perf_counter() - t0
        if not state.is_completed():
            raise self._failed(name, state, wall)
        art = state.result()
        summary = dict(getattr(art, "summary", {}) or {})
        if mapped is not None:
            summary["mapped"] = mapped
        status = "cached" if cached else "ok"
        self.stages[name] = {"status": status, "wall_s": wall, "summary": summary, "state": state.name}
        self.run.record_stage(
            name,
            status,
            wall,
            outputs=outputs_of(art),
            task_state=state.name,
            compute_wall_s=round(float(getattr(art, "wall_s", 0.0)), 3),
            summary=summary,
        )
        self.display.stage_done(name, status, wall)
        if self.progress is not None:
            self.progress.advance(name)
        if self.stop_after == name:
            self.stopped = True
        return art


@flow(name="bim-align-survey", log_prints=True, validate_parameters=False)
def survey_pipeline(
    images: str | None = None,
    mcap: str | None = None,
    bim: list[str] | None = None,
    out: str = "bim-align-run",
    preset: str = "default",
    config_file: str | None = None,
    correspondences: str | None = None,
    device: str = "auto",
    site: str | None = None,
    segmenter: Any = None,
    overrides: dict[str, Any] | None = None,
    stop_after: str | None = None,
    isolate: bool = True,
    timeouts: dict[str, float] | None = None,
    mcap_options: dict[str, Any] | None = None,
    run_notes: dict[str, Any] | None = None,
    rerun_from: str | None = None,
) -> dict[str, Any]:
    """Align a BIM to one survey; writes the run folder ``out`` and returns a summary dict.

    ``stop_after`` ends the run after the named stage (one of STAGE_ORDER); ``rerun_from`` computes
    that stage and every later one again instead of serving them from cache; ``isolate`` runs the
    heavy stages in killable subprocesses; ``timeouts`` overrides DEFAULT_TIMEOUTS_S per stage;
    ``run_notes`` are top-level facts written into ``run.json`` at the start (e.g. the service's upload).
    """
    from bim_align.config import resolve_config

    if (images is None) == (mcap is None):
        raise InputError("give exactly one of images (a folder of photos) or mcap (an MCAP log)")
    for option, value in (("stop_after", stop_after), ("rerun_from", rerun_from)):
        if value is not None and value not in STAGE_ORDER:
            raise InputError(f"{option}={value!r} is not a stage; choose one of {', '.join(STAGE_ORDER)}")
    cfg = resolve_config(preset, config_file, overrides)
    # Before any work: the folder must be new, empty or bim-align's (a photo folder inside it is fine).
    run = RunFolder.claim_for_run(out, inputs=[images, mcap])
    dev = resolve_device(device if device != "auto" else cfg.device)
    bim = [str(b) for b in (bim or [])]
    report = validate_inputs(bim, correspondences, cfg, images=images, mcap=mcap, mcap_options=mcap_options)

    key = artifact_key(site, out)
    run_id = run.start(
        cfg,
        dev,
        extra={
            "inputs": {
                "images": images,
                "mcap": mcap,
                "bim": bim,
                "config_file": config_file,
                "correspondences": correspondences,
                "site": site,
                "preset": preset,
            },
            "service": {
                "flow": "bim-align-survey",
                "artifact_key": key,
                "stop_after": stop_after,
                "rerun_from": rerun_from,
                "flow_run_id": str(flow_run.get_id()),
            },
            "preflight": report.model_dump(mode="json") if report is not None else None,
            **(run_notes or {}),
        },
    )
    ctx = {
        "run": run,
        "device": dev,
        "backend": cfg.render_backend,
        "segmenter": segmenter,
        "artifact_key": key,
        "image_dir": Path(images).resolve() if images else None,
        "mcap_path": Path(mcap).resolve() if mcap else None,
        "mcap_options": mcap_options,
        "bim_paths": [Path(b).resolve() for b in bim],
        "correspondences": Path(correspondences).resolve() if correspondences else None,
    }
    p = _Pipeline(
        run,
        key,
        {**DEFAULT_TIMEOUTS_S, **(timeouts or {})},
        isolate,
        stop_after,
        rerun=stages_from(rerun_from) if rerun_from else (),
    )
    try:
        result = _run_stages(p, cfg, ctx)
    except BaseException as e:
        # Ctrl-C, or SIGTERM (Prefect raises TerminationSignal for it): interrupted; anything else failed.
        interrupted = isinstance(e, (KeyboardInterrupt, TerminationSignal))
        run.finish(INTERRUPTED if interrupted else FAILED, error=f"{type(e).__name__}: {e}")
        raise
    result.update({"site": site, "preset": preset})
    result["status"] = run.finish(OK)
    result["run_id"] = run_id
    result["ui_artifacts"] = publish_run(result, run.root, key)
    return result


def stage_batches(s: Stage, slots: dict[str, Any], cfg: Any) -> list[list[str]]:
    """The image batches a mapped stage runs over (refined masks may need all images in one batch)."""
    names = [r.name for r in slots["survey"].images]
    if s.name == "refined-masks":
        from bim_align.priors.stage import refined_masks_batches

        return refined_masks_batches(names, cfg.priors, slots["priors"], cfg.service.batch_size)
    return image_batches(names, cfg.service.batch_size)


def _after_survey(p: _Pipeline, survey: Any) -> None:
    for s in survey.skipped:
        p.logger.warning("skipped %s: %s", s.name, s.reason)
    p.run.note(skipped=[s.model_dump() for s in survey.skipped])


def _after_sfm(p: _Pipeline, recon: Any) -> None:
    # the frame of every later output: metric ENU when GPS registered it (sfm/georef.json), else SfM's own
    p.run.note(georef=recon.summary.get("georef") or {"registered": False, "reason": "no GPS in the survey"})


_AFTER = {"survey": _after_survey, "sfm": _after_sfm}
"""What the flow records once a stage's artifact is in (facts for run.json and the log)."""


def _run_stages(p: _Pipeline, cfg: Any, ctx: dict[str, Any]) -> dict[str, Any]:
    """The stage table (``bim_align.pipeline.STAGES``) in order, each stage as its task when its inputs
    are there; returns ``survey_pipeline``'s summary dict (without status). ``run.json`` ``not_run``
    names every stage left out and why."""
    if ctx["device"] == "cpu":  # SfM's feature extraction must not try the GPU on a CPU run
        cfg = cfg.model_copy(update={"sfm": cfg.sfm.model_copy(update={"device": "cpu"})})
    table = [SURVEY_FROM_MCAP if s.name == "survey" and ctx["mcap_path"] else s for s in STAGES]
    planned = [
        s.name
        for s in table[: STAGE_ORDER.index(p.stop_after) + 1 if p.stop_after else None]
        if s.when is None or source_value(s.when, {}, cfg, ctx)
    ]
    p.progress = FlowProgress(p.key, len(planned))
    p.display.plan(planned)
    slots: dict[str, Any] = {}
    arts: dict[str, Any] = {}
    for s in table:
        reason = f"the run ends with {p.stop_after}" if p.stopped else not_run_reason(s, slots, cfg, ctx)
        if reason is not None:
            p.leave_out(s.name, reason)
            continue
        slots[s.provides] = arts[s.name] = p.run_stage(s, slots, cfg, ctx)
        if s.name in _AFTER and arts[s.name] is not None:
            _AFTER[s.name](p, arts[s.name])
    p.run.note(not_run=p.not_run)
    survey, align = slots.get("survey"), slots.get("alignment")
    return {
        "run_dir": str(p.run.root),
        "device": ctx["device"],
        "flow_run_id": str(flow_run.get_id()),
        "stages": p.stages,
        "not_run": p.not_run,
        "skipped": [s.model_dump() for s in survey.skipped] if survey is not None else [],
        "images": len(survey.images) if survey is not None else 0,
        "scale": float(align.scale) if align is not None else None,
        "bim_to_sfm": align.bim_to_sfm if align is not None else None,
        "artifacts": {k: v.content_hash() for k, v in arts.items() if isinstance(v, Artifact)},
    }


@flow(name="bim-align-demo", log_prints=True, validate_parameters=False)
def demo_pipeline(
    out: str = "demo-out",
    preset: str = "quick",
    seed: int = 0,
    device: str = "auto",
    overrides: dict[str, Any] | None = None,
    stop_after: str | None = None,
    isolate: bool = True,
    rerun_from: str | None = None,
) -> dict[str, Any]:
    """Synthesise a construction-site survey with ground truth into OUT/survey-data, then align it.

    The demo uses the synthetic survey's ground-truth label maps as M0 (SyntheticLabelSegmenter, a
    stub for tests and the demo only) since no segmentation weights ship with the package.
    """
    from bim_align.config import resolve_config

    cfg = resolve_config(preset, None, overrides)
    RunFolder.check_for_run(Path(out).resolve() / "run")  # refuse a foreign OUT/run before synthesising
    data = Path(out).resolve() / "survey-data"
    synth = T.synthesize_task.with_options(result_storage=Path(out).resolve() / ".prefect" / "results")
    kwargs = {"out_dir": str(data), "seed": seed, "cfg": cfg.synth, "preset": preset}
    info = synth(**kwargs)
    if not (data / "site.json").is_file():  # the cached survey was deleted: make it again
        info = synth.with_options(refresh_cache=True)(**kwargs)
    site = json.loads((data / "site.json").read_text())
    from bim_align.priors.segmentation import SyntheticLabelSegmenter

    over = dict(overrides or {})
    over.setdefault("bim", {}).setdefault("units", site.get("units"))
    result = survey_pipeline(
        images=str(data / "images"),
        bim=[str(data / "bim.obj")],
        out=str(Path(out).resolve() / "run"),
        preset=preset,
        correspondences=str(data / "correspondences.json"),
        device=device,
        site=f"demo-{slug(str(site.get('preset', preset)))}-{seed}",
        segmenter=SyntheticLabelSegmenter(data),
        overrides=over,
        stop_after=stop_after,
        isolate=isolate,
        rerun_from=rerun_from,
    )
    result["survey_data"] = str(data)
    result["synthetic"] = info
    return result


def use_local_prefect_home(out: str | Path) -> None:
    """With no Prefect server or home configured, keep the ephemeral API's database in the run folder.
    The ephemeral API, when used, dies with this process (``tasks.local_api``)."""
    from prefect.settings import get_current_settings

    from tasks.local_api import bind_ephemeral_api_to_parent

    bind_ephemeral_api_to_parent()
    if os.environ.get("PREFECT_API_URL") or os.environ.get("PREFECT_HOME") or get_current_settings().api.url:
        return
    home = Path(out).resolve() / ".prefect" / "home"
    home.mkdir(parents=True, exist_ok=True)
    os.environ["PREFECT_HOME"] = str(home)


def survey_flow(
    images: str | None = None,
    mcap: str | None = None,
    bim: list[str] | None = None,
    out: str = "bim-align-run",
    preset: str = "default",
    config_file: str | None = None,
    correspondences: str | None = None,
    device: str = "auto",
    site: str | None = None,
    segmenter: Any = None,
    **options: Any,
) -> dict[str, Any]:
    """Run the survey flow (``survey_pipeline``) locally; see it for the parameters.

    Without a configured Prefect server this uses Prefect's ephemeral API with its state in
    ``out/.prefect/``; with ``PREFECT_API_URL`` set, the run appears in that server's UI.
    """
    RunFolder.check_for_run(out, inputs=[images, mcap])  # before .prefect/ is made in it
    use_local_prefect_home(out)
    return survey_pipeline(
        images=images,
        mcap=mcap,
        bim=bim,
        out=out,
        preset=preset,
        config_file=config_file,
        correspondences=correspondences,
        device=device,
        site=site,
        segmenter=segmenter,
        **options,
    )


def demo_flow(
    out: str = "demo-out", preset: str = "quick", seed: int = 0, device: str = "auto", **options: Any
) -> dict[str, Any]:
    """Run the demo flow (``demo_pipeline``) locally: synthesise a survey into OUT and align it."""
    use_local_prefect_home(out)
    return demo_pipeline(out=out, preset=preset, seed=seed, device=device, **options)
