"""The pipeline's stages, once: name, library function, inputs, outputs, isolation, timeout, optional.

``STAGES`` is the one list of stages, in run order. Its names are the stage names everywhere: the
records in ``run.json``, the flow's Prefect tasks (``tasks/stages.py`` calls ``target_of(name)``),
the benchmarks (``run_stage``) and the CLI's ``--rerun-from`` / ``--end-with`` choices.

A stage's ``inputs`` are the keyword arguments of its library function, each with its source:

* ``cfg.<field>``: a field of the pipeline config (``cfg.dense``, ``cfg.seed``);
* a *slot*: the artifact an earlier stage provides (``survey``, ``recon``, ``alignment`` ...). A
  later stage that provides the same slot replaces it (``alignment`` is the latest alignment);
* a *context* value: a fact of the run, not a stage (``run``, ``device``, ``image_dir`` ...).

A stage runs when every slot it needs is filled (an input marked ``?`` may be missing) and its
``when`` source, if any, is true; ``optional`` stages are off the alignment's path (progress, metrics). This module does
not import Prefect: the flow binds the same inputs to its tasks, a benchmark calls ``run_stage``.
"""

from __future__ import annotations

import importlib
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bim_align.artifacts import Artifact, MetricsArtifact, ReportArtifact, SurveyArtifact
from bim_align.errors import InputError
from bim_align.run_folder import RunFolder

IN_PROCESS, SUBPROCESS = "in-process", "subprocess"
HOUR = 3600.0

CONTEXT = frozenset(
    {
        "run",
        "device",
        "backend",
        "segmenter",
        "image_dir",
        "mcap_path",
        "mcap_options",
        "bim_paths",
        "correspondences",
        "artifact_key",
    }
)
"""Sources that are facts of the run (given by the caller), not artifacts of a stage."""


@dataclass(frozen=True)
class Stage:
    """One pipeline stage (see the module docstring for the input sources)."""

    name: str
    target: str
    """The library function, ``module:function``; called with the bound ``inputs`` as keywords."""
    inputs: tuple[tuple[str, str], ...]
    """(parameter, source) pairs; a source ending in ``?`` may be missing (passed as None)."""
    provides: str
    """The slot its artifact fills for the stages after it."""
    outputs: tuple[str, ...]
    """Run-folder paths (relative to the run folder) it writes."""
    isolation: str = IN_PROCESS
    timeout_s: float = HOUR
    when: str | None = None
    """A source that must be true for the stage to run (``cfg.icp.enabled``); None: always."""
    batch_target: str | None = None
    """Mapped over image batches: the per-batch function (its merge is the task named ``name``)."""
    merge_inputs: tuple[tuple[str, str], ...] = ()
    """The merge step's inputs besides its ``batches`` (mapped stages only)."""
    task_only: tuple[str, ...] = ()
    """Context values only the Prefect task takes (its progress artifact's key), not the function."""
    optional: bool = False
    """Not on the alignment's path: the final alignment is the same without it (progress, metrics)."""
    task: str = ""
    """The Prefect task's name when it is not the stage's (the two survey variants)."""

    @property
    def task_name(self) -> str:
        return self.task or self.name

    @property
    def mapped(self) -> bool:
        return self.batch_target is not None

    def needs(self) -> tuple[str, ...]:
        """The slots that must be filled before it runs."""
        return tuple(src for _, src in self.inputs if _is_slot(src))


def _inputs(spec: str) -> tuple[tuple[str, str], ...]:
    """``"survey cfg=cfg.sfm run"`` -> (("survey", "survey"), ("cfg", "cfg.sfm"), ("run", "run"))."""
    out = []
    for item in spec.split():
        param, _, src = item.partition("=")
        out.append((param, src or param))
    return tuple(out)


def _is_slot(src: str) -> bool:
    return not src.endswith("?") and not src.startswith("cfg.") and src not in CONTEXT


_TRAIN = "survey recon bim alignment priors cfg=cfg.{phase} run device backend icp_cfg=cfg.icp"

STAGES: tuple[Stage, ...] = (
    Stage(
        "survey",
        "bim_align.pipeline:survey_from_folder",
        _inputs("image_dir run"),
        "survey",
        ("survey.json",),
        timeout_s=0.5 * HOUR,
        task="scan-survey",
    ),
    Stage(
        "sfm",
        "bim_align.reconstruct.sfm:run_sfm",
        _inputs("survey cfg=cfg.sfm run"),
        "recon",
        ("sfm/",),
        SUBPROCESS,
        6 * HOUR,
    ),
    Stage(
        "dense",
        "bim_align.reconstruct.dense:run_dense",
        _inputs("survey recon cfg=cfg.dense run device"),
        "dense",
        ("dense/dense.ply",),
        SUBPROCESS,
        6 * HOUR,
    ),
    Stage(
        "building",
        "bim_align.priors.building_vote:extract_building",
        _inputs("dense recon cfg=cfg.building run survey=survey?"),
        "building",
        ("dense/building.ply",),
    ),
    Stage(
        "load-bim", "bim_align.io.bim:load_bim", _inputs("paths=bim_paths cfg=cfg.bim run"), "bim", ("bim/",)
    ),
    Stage(
        "initial-alignment",
        "bim_align.align.initial:run_initial",
        _inputs("bim building recon cfg=cfg.init run seed=cfg.seed survey=survey?"),
        "alignment",
        ("alignment.json",),
    ),
    Stage(
        "icp",
        "bim_align.align.icp:run_icp",
        _inputs("bim building alignment cfg=cfg.icp run"),
        "alignment",
        ("alignment.json",),
        when="cfg.icp.enabled",
    ),
    Stage(
        "m0-and-depth",
        "bim_align.priors.stage:run_m0_and_depth",
        _inputs("survey recon dense building cfg=cfg.priors run segmenter"),
        "priors",
        ("priors/masks/M0/", "priors/depth/", "priors/calibration.json"),
        timeout_s=4 * HOUR,
        batch_target="bim_align.priors.stage:m0_depth_batch",
        merge_inputs=_inputs("run"),
    ),
    Stage(
        "coarse-alignment",
        "bim_align.align.refine:run_coarse",
        _inputs(_TRAIN.format(phase="coarse")),
        "alignment",
        ("alignment.json", "overlays/coarse/"),
        SUBPROCESS,
        6 * HOUR,
        task_only=("artifact_key",),
    ),
    Stage(
        "refined-masks",
        "bim_align.priors.stage:run_refined_masks",
        _inputs("survey recon bim alignment priors cfg=cfg.priors run"),
        "priors",
        ("priors/masks/M1/", "priors/masks/M3/", "priors/summary.json"),
        timeout_s=4 * HOUR,
        batch_target="bim_align.priors.stage:refined_masks_batch",
        merge_inputs=_inputs("priors cfg=cfg.priors run"),
    ),
    Stage(
        "fine-alignment",
        "bim_align.align.refine:run_fine",
        _inputs(_TRAIN.format(phase="fine")),
        "alignment",
        ("alignment.json", "overlays/fine/"),
        SUBPROCESS,
        24 * HOUR,
        task_only=("artifact_key",),
    ),
    Stage(
        "aligned-bim",
        "bim_align.pipeline:aligned_bim",
        _inputs("bim alignment run"),
        "aligned_bim",
        ("aligned_bim.ply", "aligned_bim.glb"),
        timeout_s=0.5 * HOUR,
    ),
    Stage(
        "progress",
        "bim_align.progress.stage:run_progress",
        _inputs("run bim alignment building cfg=cfg.progress"),
        "progress",
        ("progress/", "bim_frame/"),
        optional=True,
    ),
    Stage(
        "metrics",
        "bim_align.pipeline:metrics",
        _inputs("run correspondences alignment"),
        "metrics",
        ("metrics.json",),
        timeout_s=0.5 * HOUR,
        when="correspondences",
        optional=True,
    ),
    Stage(
        "report",
        "bim_align.pipeline:report",
        _inputs("run alignment metrics=metrics? progress=progress?"),
        "report",
        ("report.md", "report.html", "overlays/"),
    ),
)

SURVEY_FROM_MCAP = Stage(
    "survey",
    "bim_align.pipeline:survey_from_mcap",
    _inputs("mcap_path run options=mcap_options"),
    "survey",
    ("survey.json", "images/"),
    timeout_s=0.5 * HOUR,
    task="ingest-mcap",
)
"""The survey stage when the input is an MCAP log rather than a photo folder."""

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)
_BY_NAME = {s.name: s for s in STAGES}
ISOLATED = frozenset(s.name for s in STAGES if s.isolation == SUBPROCESS)
DEFAULT_TIMEOUTS_S: dict[str, float] = {s.name: s.timeout_s for s in STAGES}


def stage(name: str) -> Stage:
    """The stage called ``name``; ``InputError`` listing the stage names for anything else."""
    try:
        return _BY_NAME[name]
    except KeyError:
        raise InputError(f"{name!r} is not a stage; choose one of {', '.join(STAGE_NAMES)}") from None


def target_of(name: str, batch: bool = False) -> str:
    """``module:function`` of stage ``name`` (its per-batch function with ``batch``); ``scan-survey`` and
    ``ingest-mcap`` (task names) are the two survey variants."""
    s = {"scan-survey": _BY_NAME["survey"], "ingest-mcap": SURVEY_FROM_MCAP}.get(name) or stage(name)
    return (s.batch_target or "") if batch else s.target


def stages_from(first: str | None = None, last: str | None = None) -> tuple[str, ...]:
    """The stage names from ``first`` through ``last`` (inclusive, in run order)."""
    i = STAGE_NAMES.index(stage(first).name) if first else 0
    j = STAGE_NAMES.index(stage(last).name) + 1 if last else len(STAGE_NAMES)
    return STAGE_NAMES[i:j]


# --- binding inputs -------------------------------------------------------------------------------


def source_value(src: str, slots: Mapping[str, Any], cfg: Any, context: Mapping[str, Any]) -> Any:
    """The value of one input source (None when a slot or context value is missing)."""
    src = src.rstrip("?")
    if src.startswith("cfg."):
        value = cfg
        for part in src[4:].split("."):
            value = getattr(value, part)
        return value
    return (context if src in CONTEXT else slots).get(src)


def bind(
    s: Stage,
    slots: Mapping[str, Any],
    cfg: Any,
    context: Mapping[str, Any],
    inputs: tuple[tuple[str, str], ...] | None = None,
) -> dict[str, Any]:
    """The keyword arguments of stage ``s`` (or of ``inputs``, e.g. its merge step's). A context value
    the caller did not give is left out, so the function's own default applies."""
    return {
        param: source_value(src, slots, cfg, context)
        for param, src in (s.inputs if inputs is None else inputs)
        if src not in CONTEXT or src in context
    }


def not_run_reason(s: Stage, slots: Mapping[str, Any], cfg: Any, context: Mapping[str, Any]) -> str | None:
    """Why stage ``s`` cannot run now (a slot it needs is empty, its ``when`` is false), or None."""
    if s.when is not None and not source_value(s.when, slots, cfg, context):
        return f"{s.when} is not set" if s.when in CONTEXT else f"{s.when} is false"
    missing = [src for src in s.needs() if slots.get(src) is None]
    if missing:
        return "no " + ", ".join(missing) + " (an earlier stage did not run)"
    return None


def call_target(target: str, kwargs: Mapping[str, Any]) -> Any:
    """Import ``module:function`` and call it with ``kwargs``."""
    module_name, _, fn_name = target.partition(":")
    fn: Any = importlib.import_module(module_name)
    for part in fn_name.split("."):
        fn = getattr(fn, part)
    return fn(**kwargs)


def run_stage(name: str, inputs: Mapping[str, Any], cfg: Any, run: RunFolder, **context: Any) -> Any:
    """Run stage ``name`` in this process (no Prefect, no cache): its library function with the slots
    in ``inputs`` (``{"survey": ..., "recon": ...}``), the config's sections and ``context``
    (``device=`` ...); returns its artifact. ``InputError`` when a slot it needs is missing."""
    s = SURVEY_FROM_MCAP if name == "survey" and "mcap_path" in context else stage(name)
    ctx = {"run": run, **context}
    missing = [src for src in s.needs() if inputs.get(src) is None]
    if missing:
        raise InputError(f"stage {name} needs {', '.join(missing)}: run the stages that provide them first")
    return call_target(s.target, bind(s, inputs, cfg, ctx))


# --- stage functions whose library call needs a line of glue ---------------------------------------


def survey_from_folder(image_dir: Path, run: RunFolder, source: str = "folder") -> SurveyArtifact:
    """The photos of the survey (names, hashes, sizes, skipped files), written as ``survey.json``."""
    from bim_align.io import images

    return images.write_survey(images.scan_survey(image_dir, run.root, source=source), run.survey_json)


def survey_from_mcap(mcap_path: Path, run: RunFolder, options: Any = None) -> SurveyArtifact:
    """Images and GPS fixes of an MCAP log, written as a survey folder inside the run folder."""
    from bim_align.io.images import write_survey
    from bim_align.io.mcap import McapConfig, ingest_mcap

    art = ingest_mcap(mcap_path, run.root / "images", run.root, McapConfig.model_validate(options or {}))
    return write_survey(art, run.survey_json)


def aligned_bim(bim: Any, alignment: Any, run: RunFolder) -> Artifact:
    """``aligned_bim.ply`` and ``.glb``: the BIM mesh moved into the SfM frame by the final similarity."""
    from bim_align.evaluate.export import write_aligned_bim

    t0 = time.perf_counter()
    mesh_path = bim.path("npz")  # the float64 BIM
    glb = run.aligned_bim_ply.with_suffix(".glb")
    mesh = write_aligned_bim(mesh_path, alignment.bim_to_sfm, run.aligned_bim_ply, glb)
    art = Artifact(run_dir=str(run.root))
    art.add_file("ply", run.aligned_bim_ply)
    art.add_file("glb", glb)
    art.summary = {"faces": len(mesh.faces), "scale": float(alignment.scale)}
    art.wall_s = time.perf_counter() - t0
    return art


def metrics(run: RunFolder, correspondences: str | Path, alignment: Any = None) -> MetricsArtifact:
    """``metrics.json`` from the annotated correspondences (``alignment`` only keys the task's cache)."""
    from bim_align.evaluate.metrics import evaluate_run

    return evaluate_run(str(run.root), str(correspondences))


def report(
    run: RunFolder, alignment: Any = None, metrics: Any = None, progress: Any = None
) -> ReportArtifact:
    """Overlays, ``report.md`` and ``report.html`` (the other inputs only key the task's cache)."""
    from bim_align.evaluate.report import write_report

    return write_report(str(run.root))


__all__ = [
    "CONTEXT",
    "DEFAULT_TIMEOUTS_S",
    "ISOLATED",
    "STAGES",
    "STAGE_NAMES",
    "SURVEY_FROM_MCAP",
    "Stage",
    "bind",
    "call_target",
    "not_run_reason",
    "run_stage",
    "source_value",
    "stage",
    "stages_from",
    "target_of",
]
