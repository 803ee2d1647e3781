"""Which M0, instance and depth models the priors config asks for, checked before any long stage.

``validate_models(cfg)`` checks every configured model file in milliseconds and is meant to run
before any long stage.
"""

from __future__ import annotations

from pathlib import Path

from bim_align.errors import InputError
from bim_align.io.colmap import SparseModel
from bim_align.priors.config import PriorsConfig
from bim_align.priors.depth import check_depth_model
from bim_align.priors.instances import (
    InstanceSegmenter,
    OnnxPromptSegmenter,
    SuperpixelInstances,
    check_prompt_models,
)
from bim_align.priors.models import load_names, read_signature, require_ranks
from bim_align.priors.segmentation import (
    BackgroundSegmenter,
    SegmenterInputs,
    background_ids,
    build_segmenter,
)
from bim_align.priors.surface import gate_files


def segmenter_kind(cfg: PriorsConfig) -> str:
    if cfg.segmenter != "auto":
        return cfg.segmenter
    if cfg.segmentation_model:
        return "onnx"
    if cfg.instance_encoder and cfg.instance_decoder:
        return "onnx_prompt"
    # the surface M0 beat the projected cloud on every zoo tuning site (benchmarks/masks.py)
    return "surface"


def instance_kind(cfg: PriorsConfig) -> str:
    if cfg.instance_segmenter != "auto":
        return cfg.instance_segmenter
    return "onnx" if cfg.instance_encoder and cfg.instance_decoder else "superpixels"


def depth_kind(cfg: PriorsConfig) -> str:
    if cfg.depth_source != "auto":
        return cfg.depth_source
    return "onnx" if cfg.depth_model else "dense"


def validate_models(cfg: PriorsConfig) -> dict[str, str]:
    """Check every model file the config will use; ``InputError`` naming the file if any is unusable.

    Reads only graph signatures and the name maps, so it takes milliseconds: the flow calls it
    before SfM. Returns {role: resolved path} of the files checked.
    """
    checked: dict[str, str] = {}
    seg, inst, dep = segmenter_kind(cfg), instance_kind(cfg), depth_kind(cfg)
    if seg == "onnx":
        if not cfg.segmentation_model or not cfg.segmentation_classes:
            raise InputError(
                "priors.segmenter='onnx' needs priors.segmentation_model (an .onnx file) and "
                "priors.segmentation_classes (a JSON list or {id: name} map)"
            )
        check_semantic(cfg.segmentation_model, cfg.segmentation_classes, cfg.background_classes)
        checked.update(
            segmentation_model=str(Path(cfg.segmentation_model).resolve()),
            segmentation_classes=str(Path(cfg.segmentation_classes).resolve()),
        )
    if seg == "surface":
        gate = gate_files(cfg.surface_gate_model)
        if gate is not None:
            check_semantic(*gate, [*cfg.background_classes, "not building"])
            checked.update(
                surface_gate_model=str(gate[0].resolve()), surface_gate_classes=str(gate[1].resolve())
            )
    if seg == "onnx_prompt" or inst == "onnx":
        if not (cfg.instance_encoder and cfg.instance_decoder and cfg.instance_vocabulary):
            raise InputError(
                "the ONNX prompt segmenter needs priors.instance_encoder, priors.instance_decoder and "
                "priors.instance_vocabulary (JSON list of the prompts baked into the decoder)"
            )
        check_prompt_models(cfg.instance_encoder, cfg.instance_decoder)
        load_names(cfg.instance_vocabulary, "instance vocabulary")
        checked.update(
            instance_encoder=str(Path(cfg.instance_encoder).resolve()),
            instance_decoder=str(Path(cfg.instance_decoder).resolve()),
            instance_vocabulary=str(Path(cfg.instance_vocabulary).resolve()),
        )
    if dep == "onnx":
        if not cfg.depth_model:
            raise InputError("priors.depth_source='onnx' needs priors.depth_model (an .onnx file)")
        check_depth_model(cfg.depth_model)
        checked["depth_model"] = str(Path(cfg.depth_model).resolve())
    return checked


def check_semantic(model: str | Path, classes: str | Path, background: list[str]) -> None:
    """``InputError`` unless ``model`` has the semantic contract and ``classes`` names a background class."""
    sig = read_signature(model, "segmentation")
    require_ranks(sig, "segmentation", first_input=(4,), first_output=(4,))
    names = load_names(classes, "segmentation classes")
    if not background_ids(names, background):
        raise InputError(
            f"segmentation classes {classes}: no class matches the background "
            f"classes {background}; edit priors.background_classes or the class map"
        )
    c = sig.outputs[0].shape[1]
    if isinstance(c, int) and c > 0 and max(names) >= c:
        raise InputError(
            f"segmentation model {model} outputs {c} classes but {classes} names id {max(names)}"
        )


def make_instance_segmenter(cfg: PriorsConfig) -> InstanceSegmenter:
    if instance_kind(cfg) == "onnx":
        validate_models(cfg)
        return OnnxPromptSegmenter(
            cfg.instance_encoder,
            cfg.instance_decoder,
            cfg.instance_vocabulary,
            input_size=cfg.instance_input_size,
            mean=cfg.segmentation_mean,
            std=cfg.segmentation_std,
            score_threshold=cfg.instance_score_threshold,
        )
    return SuperpixelInstances(cfg.superpixel_scale, cfg.superpixel_min_size_fraction)


def make_segmenter(
    cfg: PriorsConfig,
    sparse: SparseModel | None = None,
    dense_ply: Path | None = None,
    building_ply: Path | None = None,
    depth_dir: Path | None = None,
    survey_dir: Path | None = None,
) -> BackgroundSegmenter:
    """The configured M0 segmenter, built by its ``segmentation.SEGMENTERS`` entry."""
    return build_segmenter(
        segmenter_kind(cfg), SegmenterInputs(cfg, sparse, dense_ply, building_ply, depth_dir, survey_dir)
    )
