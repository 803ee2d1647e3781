"""One thin Prefect task per pipeline stage: no maths, only caching, retries, isolation and progress.

Each task calls the library function the stage table names (``bim_align.pipeline.target_of``,
imported lazily when the task runs) with its own parameters, which are that function's, and returns
the stage's pydantic artifact. Tasks are defined with the
retry rule, the content-hash cache key (which also sets aside result files bim-align did not write)
and the JSON result serializer (results never pickle); the flow binds the result storage (inside
the run folder) and the per-stage timeout with ``Task.with_options`` at run time.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from prefect import Task, task

from bim_align.artifacts import (
    AlignmentArtifact,
    Artifact,
    BimArtifact,
    BuildingCloudArtifact,
    DenseCloudArtifact,
    MetricsArtifact,
    PriorsArtifact,
    ReconstructionArtifact,
    ReportArtifact,
    SurveyArtifact,
)
from bim_align.pipeline import target_of
from bim_align.run_folder import RunFolder
from tasks.results import ResultJSONSerializer
from tasks.runtime import (
    ProgressFn,
    WorkerLostError,
    crash_outcome,
    describe_inputs,
    retry_delays,
    retry_on_transient,
    run_isolated,
    stage_cache_key,
)

_COMMON: dict[str, Any] = {
    "cache_key_fn": stage_cache_key,
    "persist_result": True,
    "result_serializer": ResultJSONSerializer(),
    "retries": 2,
    "retry_delay_seconds": retry_delays(),
    "retry_jitter_factor": 0.2,
    "retry_condition_fn": retry_on_transient,
}


def _call(
    target: str,
    *args: Any,
    isolate: bool = False,
    timeout_s: float | None = None,
    progress: ProgressFn | None = None,
    **kwargs: Any,
) -> Any:
    """Call a library stage function, in this process or in a killable subprocess.

    A subprocess that dies without a result is retried once (``WorkerLostError`` is transient); the
    second death in the same task run is a ``DeterministicCrashError`` naming the stage and its input.
    """
    if isolate:
        try:
            return run_isolated(target, *args, timeout_s=timeout_s, progress=progress, **kwargs)
        except WorkerLostError as lost:
            from prefect.runtime import task_run

            run_id = task_run.id
            outcome = crash_outcome(
                str(run_id) if run_id else f"{target}:{describe_inputs(args, kwargs)}",
                task_run.task_name or target,
                lost,
                describe_inputs(args, kwargs),
            )
            if outcome is lost:
                raise
            raise outcome from lost
    module_name, _, fn_name = target.partition(":")
    fn = getattr(importlib.import_module(module_name), fn_name)
    if progress is not None:
        kwargs["progress"] = progress
    return fn(*args, **kwargs)


def progress_reporter(key: str | None, description: str, stage: str | None = None) -> ProgressFn:
    """A progress callable (step, total, info) that keeps a Prefect progress artifact up to date and,
    for ``stage``, the command's console display (``bim_align.console``).

    Updates are throttled to whole percent steps so a 30k-step schedule does not flood the API.
    """
    from prefect.artifacts import create_progress_artifact, update_progress_artifact

    from bim_align.console import current_display

    artifact_id = create_progress_artifact(0.0, key=key, description=description)
    last = {"pct": -1.0}
    display = current_display()

    def report(step: int, total: int, info: dict[str, Any] | None = None) -> None:
        pct = 100.0 * min(max(step, 0), max(total, 1)) / max(total, 1)
        if stage is not None:
            display.step(stage, step, total, info)
        if pct - last["pct"] >= 1.0 or step >= total:
            last["pct"] = pct
            loss = (info or {}).get("loss")
            text = description + (
                f" (step {step}/{total}, loss {loss:.4g})"
                if isinstance(loss, (int, float))
                else f" (step {step}/{total})"
            )
            update_progress_artifact(artifact_id, pct, description=text)

    return report


# --- survey ---------------------------------------------------------------------------------------


@task(name="scan-survey", **_COMMON)
def scan_survey_task(image_dir: Path, run: RunFolder, source: str = "folder") -> SurveyArtifact:
    """The photos of the survey: names, hashes, sizes, and the skipped files with the reason."""
    return _call(target_of("scan-survey"), image_dir=image_dir, run=run, source=source)


@task(name="ingest-mcap", **_COMMON)
def ingest_mcap_task(mcap_path: Path, run: RunFolder, options: Any = None) -> SurveyArtifact:
    """Images and GPS fixes of an MCAP log, written as a survey folder inside the run folder."""
    return _call(target_of("ingest-mcap"), mcap_path=mcap_path, run=run, options=options)


# --- reconstruction -------------------------------------------------------------------------------


@task(name="sfm", **_COMMON)
def sfm_task(
    survey: SurveyArtifact, cfg: Any, run: RunFolder, isolate: bool = True, timeout_s: float | None = None
) -> ReconstructionArtifact:
    """COLMAP SfM (native code: isolated so a timeout really stops it)."""
    return _call(target_of("sfm"), survey=survey, cfg=cfg, run=run, isolate=isolate, timeout_s=timeout_s)


@task(name="dense", **_COMMON)
def dense_task(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    cfg: Any,
    run: RunFolder,
    device: str = "cpu",
    isolate: bool = True,
    timeout_s: float | None = None,
) -> DenseCloudArtifact:
    """Dense cloud (native/torch: isolated)."""
    return _call(
        target_of("dense"),
        survey=survey,
        recon=recon,
        cfg=cfg,
        run=run,
        device=device,
        isolate=isolate,
        timeout_s=timeout_s,
    )


@task(name="building", **_COMMON)
def building_task(
    dense: DenseCloudArtifact,
    recon: ReconstructionArtifact,
    cfg: Any,
    run: RunFolder,
    survey: SurveyArtifact | None = None,
) -> BuildingCloudArtifact:
    """The building's points: ground removal, DBSCAN, the footprint, the photos' vote."""
    return _call(target_of("building"), dense=dense, recon=recon, cfg=cfg, run=run, survey=survey)


@task(name="load-bim", **_COMMON)
def load_bim_task(paths: list[Path], cfg: Any, run: RunFolder) -> BimArtifact:
    """The BIM as a triangle mesh with per-face elements (``bim/``)."""
    return _call(target_of("load-bim"), paths=[str(p) for p in paths], cfg=cfg, run=run)


# --- alignment ------------------------------------------------------------------------------------


@task(name="initial-alignment", **_COMMON)
def initial_task(
    bim: BimArtifact,
    building: BuildingCloudArtifact,
    recon: ReconstructionArtifact,
    cfg: Any,
    run: RunFolder,
    seed: int = 0,
    survey: SurveyArtifact | None = None,
) -> AlignmentArtifact:
    """24 cube rotations + PCA + footprint IoU, verified; near ties broken by the photos' edges (stage 'init')."""
    return _call(
        target_of("initial-alignment"),
        bim=bim,
        building=building,
        recon=recon,
        cfg=cfg,
        run=run,
        seed=seed,
        survey=survey,
    )


@task(name="icp", **_COMMON)
def icp_task(
    bim: BimArtifact, building: BuildingCloudArtifact, alignment: AlignmentArtifact, cfg: Any, run: RunFolder
) -> AlignmentArtifact:
    """ICP with scale (stage 'icp')."""
    return _call(target_of("icp"), bim=bim, building=building, alignment=alignment, cfg=cfg, run=run)


@task(name="m0-and-depth-batch", **_COMMON)
def m0_depth_batch_task(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    dense: DenseCloudArtifact,
    building: BuildingCloudArtifact,
    cfg: Any,
    run: RunFolder,
    names: list[str],
    segmenter: Any = None,
) -> Any:
    """M0 and calibrated depth for one batch of images (mapped over the survey; ``tasks.runners``)."""
    return _call(
        target_of("m0-and-depth", batch=True),
        survey=survey,
        recon=recon,
        dense=dense,
        building=building,
        cfg=cfg,
        run=run,
        names=names,
        segmenter=segmenter,
    )


@task(name="m0-and-depth", **_COMMON)
def m0_depth_merge_task(batches: list[Any], run: RunFolder) -> PriorsArtifact:
    """The M0/depth stage's artifact and ``priors/calibration.json`` from its batches."""
    return _call("bim_align.priors.stage:merge_m0_depth", batches=batches, run=run)


@task(name="refined-masks-batch", **_COMMON)
def refined_masks_batch_task(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact,
    cfg: Any,
    run: RunFolder,
    names: list[str],
    stage: str = "coarse",
    segmenter: Any = None,
) -> Any:
    """Masks M1..M3 of one batch of images from the BIM rendered at the ``stage`` alignment (mapped)."""
    return _call(
        target_of("refined-masks", batch=True),
        survey=survey,
        recon=recon,
        bim=bim,
        alignment=alignment,
        priors=priors,
        cfg=cfg,
        run=run,
        names=names,
        stage=stage,
        segmenter=segmenter,
    )


@task(name="refined-masks", **_COMMON)
def refined_masks_merge_task(
    batches: list[Any], priors: PriorsArtifact, cfg: Any, run: RunFolder
) -> PriorsArtifact:
    """The refined-masks artifact and ``priors/summary.json`` from its batches."""
    return _call(
        "bim_align.priors.stage:merge_refined_masks", batches=batches, priors=priors, cfg=cfg, run=run
    )


def _train(phase: str, artifact_key: str | None, **kwargs: Any) -> AlignmentArtifact:
    """Stage ``<phase>-alignment`` with its progress reported to the UI (and the console's display)."""
    name = f"{phase}-alignment"
    progress = progress_reporter(
        f"{artifact_key}-{phase}-progress" if artifact_key else None, f"{phase} 3DGS alignment", stage=name
    )
    return _call(target_of(name), progress=progress, **kwargs)


@task(name="coarse-alignment", **_COMMON)
def coarse_task(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact,
    cfg: Any,
    run: RunFolder,
    device: str = "cpu",
    backend: str = "auto",
    icp_cfg: Any = None,
    isolate: bool = True,
    timeout_s: float | None = None,
    artifact_key: str | None = None,
) -> AlignmentArtifact:
    """Coarse 3DGS alignment of the Sim(3) (stage 'coarse'; ``icp_cfg``: its ICP polish); reports progress."""
    return _train(
        "coarse",
        artifact_key,
        survey=survey,
        recon=recon,
        bim=bim,
        alignment=alignment,
        priors=priors,
        cfg=cfg,
        run=run,
        device=device,
        backend=backend,
        icp_cfg=icp_cfg,
        isolate=isolate,
        timeout_s=timeout_s,
    )


@task(name="fine-alignment", **_COMMON)
def fine_task(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact,
    cfg: Any,
    run: RunFolder,
    device: str = "cpu",
    backend: str = "auto",
    icp_cfg: Any = None,
    isolate: bool = True,
    timeout_s: float | None = None,
    artifact_key: str | None = None,
) -> AlignmentArtifact:
    """Fine 3DGS alignment (stage 'fine'; ``icp_cfg``: its ICP polish); reports progress."""
    return _train(
        "fine",
        artifact_key,
        survey=survey,
        recon=recon,
        bim=bim,
        alignment=alignment,
        priors=priors,
        cfg=cfg,
        run=run,
        device=device,
        backend=backend,
        icp_cfg=icp_cfg,
        isolate=isolate,
        timeout_s=timeout_s,
    )


# --- outputs --------------------------------------------------------------------------------------


@task(name="aligned-bim", **_COMMON)
def aligned_bim_task(bim: BimArtifact, alignment: AlignmentArtifact, run: RunFolder) -> Artifact:
    """``aligned_bim.ply`` and ``.glb``: the BIM mesh moved into the SfM frame by the final similarity."""
    return _call(target_of("aligned-bim"), bim=bim, alignment=alignment, run=run)


@task(name="progress", **_COMMON)
def progress_task(
    bim: BimArtifact, alignment: AlignmentArtifact, building: BuildingCloudArtifact, cfg: Any, run: RunFolder
) -> Artifact:
    """Per-element progress (``progress/``) and the survey in BIM coordinates (``bim_frame/``)."""
    return _call(target_of("progress"), run=run, bim=bim, alignment=alignment, cfg=cfg, building=building)


@task(name="metrics", **_COMMON)
def metrics_task(run: RunFolder, correspondences: Path, alignment: AlignmentArtifact) -> MetricsArtifact:
    """``metrics.json`` from the annotated correspondences (alignment is keyed so new results re-evaluate)."""
    return _call(target_of("metrics"), run=run, correspondences=correspondences, alignment=alignment)


@task(name="report", **_COMMON)
def report_task(
    run: RunFolder,
    alignment: AlignmentArtifact | None = None,
    metrics: MetricsArtifact | None = None,
    progress: Artifact | None = None,
) -> ReportArtifact:
    """Overlays, ``report.md`` and ``report.html`` (keyed by what they show, the progress stage's included)."""
    return _call(target_of("report"), run=run, alignment=alignment, metrics=metrics, progress=progress)


# --- demo -----------------------------------------------------------------------------------------


@task(name="synthesize", **_COMMON)
def synthesize_task(out_dir: str, seed: int, cfg: Any, preset: str) -> dict[str, Any]:
    """A synthetic survey with ground truth (demo and tests); keyed by seed, preset and config."""
    from bim_align.synthetic.generate import generate_survey

    return generate_survey(out_dir, seed=seed, cfg=cfg, preset=preset)


TASKS: dict[str, Task] = {t.name: t for t in list(globals().values()) if isinstance(t, Task)}
"""Task name -> task: the flow looks up each stage's task here (``Stage.task_name``; mapped stages'
batches as ``<name>-batch``)."""
