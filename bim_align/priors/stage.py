"""The priors stages: M0 and calibrated inverse depth, then M1/M2/M3 from an alignment stage.

Outputs (run folder contract): ``priors/masks/{M0,M1,M2,M3}/<stem>.png`` (0/255),
``priors/depth/<stem>.npy`` (inverse depth float32 in SfM units, 0 = invalid; only for views whose
calibration passed), ``priors/calibration.json``, ``priors/summary.json`` (per view of the refined masks: ``m0_m1_iou``,
``m0_evidence``, ``m0_trusted``; ``median_m0_m1_iou``, ``m0_untrusted``) and ``priors/index.json`` (per-image input hashes:
an image whose output exists with the same input hash is skipped). Every product is at the priors'
working size: the SfM camera scaled to ``PriorsConfig.max_long_side`` (``priors/cameras.json`` has
each view's camera; photos are decoded straight to it), so readers rescale to their own size.

``validate_models(cfg)`` checks every configured model file in milliseconds and is meant to run
before any long stage.

The stage is written in four modules, each named for what it does: ``model_choice`` (which models,
checked), ``inputs`` (what the stages read, and the per-image input index), ``m0_stage`` (stage 1)
and ``refined_stage`` (stage 2). This module keeps the entry points the flow, the tasks and the
benchmarks import by this name (``bim_align.priors.stage:run_m0_and_depth`` ...).
"""

from __future__ import annotations

from bim_align.priors.inputs import load_image, read_mesh, read_points
from bim_align.priors.m0_stage import M0DepthBatch, m0_depth_batch, merge_m0_depth, run_m0_and_depth
from bim_align.priors.model_choice import (
    depth_kind,
    instance_kind,
    make_instance_segmenter,
    make_segmenter,
    segmenter_kind,
    validate_models,
)
from bim_align.priors.refined_stage import (
    RefinedMasksBatch,
    merge_refined_masks,
    refined_masks_batch,
    refined_masks_batches,
    resolved_m3_source,
    run_refined_masks,
)

__all__ = [
    "M0DepthBatch",
    "RefinedMasksBatch",
    "depth_kind",
    "instance_kind",
    "load_image",
    "m0_depth_batch",
    "make_instance_segmenter",
    "make_segmenter",
    "merge_m0_depth",
    "merge_refined_masks",
    "read_mesh",
    "read_points",
    "refined_masks_batch",
    "refined_masks_batches",
    "resolved_m3_source",
    "run_m0_and_depth",
    "run_refined_masks",
    "segmenter_kind",
    "validate_models",
]
