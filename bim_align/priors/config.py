"""Configs of the masks and depth priors (paper sections 2.4-2.5)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import Field, PositiveFloat, PositiveInt, field_validator

from bim_align.configbase import StageConfig, UnitFloat

PAPER_BACKGROUND_PROMPTS = [
    "dirt",
    "bush",
    "tree",
    "car",
    "sky",
    "crane",
    "container",
    "road",
    "fence",
    "metal",
]


class PriorsConfig(StageConfig):
    segmenter: str = "auto"
    """M0 source, by name in ``bim_align.priors.segmentation.SEGMENTERS``: 'onnx', 'onnx_prompt',
    'projected_cloud', 'surface', 'synthetic_labels' or a registered one. 'auto' = ONNX semantic model when
    configured, else the prompt model (background prompts) when configured, else the no-weights 'surface':
    the building cloud's 2.5D footprint model ray cast into the views, z-buffered against the dense depth (no
    MVS holes). 'projected_cloud': the building cloud's points splatted into the views (holes where MVS found
    no points). 'synthetic_labels' is for tests/demo."""
    segmenter_options: dict[str, dict[str, Any]] = {}
    """Settings of segmenters that declare their own (``SegmenterEntry.options``), by segmenter name."""
    segmentation_model: str | None = None
    """Path to an ONNX semantic segmentation model."""
    segmentation_classes: str | None = None
    """Path to a JSON list or map of the model's class names."""
    background_classes: list[str] = PAPER_BACKGROUND_PROMPTS
    """Classes whose union is background; M0 is its complement."""
    instance_segmenter: Literal["auto", "onnx", "superpixels"] = "auto"
    """Instance masks for M2: a prompt-based ONNX model, or no-weights superpixels."""
    instance_encoder: str | None = None
    """Path to the ONNX image encoder of the prompt-based instance segmenter."""
    instance_decoder: str | None = None
    """Path to the ONNX mask decoder of the prompt-based instance segmenter."""
    beta: float = Field(0.9, ge=0, le=1)
    """Keep an instance mask when more than this fraction of its pixels lie inside M1."""
    max_long_side: int | None = Field(1024, ge=16)
    """Pixel budget: the priors work at, and store their masks and depth maps at, the SfM camera scaled to
    this long side (px; ``priors/cameras.json`` has each view's camera); photos are decoded straight to it.
    None: the SfM camera's size. Readers rescale to their own working size."""
    depth_source: Literal["auto", "onnx", "dense"] = "auto"
    """Monocular ONNX depth (calibrated) or the dense reconstruction's depth maps."""
    depth_model: str | None = None
    """Path to an ONNX monocular inverse-depth model."""
    min_calibration_points: int = Field(30, ge=0)
    """Views with fewer visible SfM points are dropped from depth supervision."""
    max_calibration_residual: float = Field(0.1, gt=0)
    """Views whose robust relative residual exceeds this are dropped."""
    segmentation_input_size: list[PositiveInt] = Field(
        default_factory=lambda: [512, 512], min_length=2, max_length=2
    )
    """(height, width) the ONNX segmenter's input is resized to when the model's input size is dynamic."""
    segmentation_mean: list[UnitFloat] = Field(
        default_factory=lambda: [0.485, 0.456, 0.406], min_length=3, max_length=3
    )
    """Per-channel RGB mean subtracted from [0,1] pixels before segmentation (ImageNet, as SegFormer)."""
    segmentation_std: list[PositiveFloat] = Field(
        default_factory=lambda: [0.229, 0.224, 0.225], min_length=3, max_length=3
    )
    """Per-channel RGB std dividing [0,1] pixels before segmentation."""
    instance_vocabulary: str | None = None
    """Path to a JSON list of the text prompts baked into the ONNX decoder, in prompt-id order."""
    instance_prompts: list[str] = Field(
        default_factory=lambda: [
            *PAPER_BACKGROUND_PROMPTS,
            "building",
            "wall",
            "slab",
            "column",
            "roof",
            "window",
        ]
    )
    """Text prompts whose instances refine M1 into M2."""
    instance_input_size: list[PositiveInt] = Field(
        default_factory=lambda: [1008, 1008], min_length=2, max_length=2
    )
    """(height, width) of the instance encoder's input when the model's input size is dynamic."""
    instance_score_threshold: float = Field(0.5, ge=0, le=1)
    """Instances whose decoder score is below this are discarded."""
    m3_source: Literal["auto", "M0", "trusted_M0", "evidence_M0", "photo_consistency"] = "auto"
    """M3 = M2 intersect this: 'M0' (the paper); 'photo_consistency' (M0 where the dense stage measured the
    pixel, elsewhere, in M0's MVS holes, the M1 pixels whose BIM surface colour agrees across the views that
    see it, which drops occluders and unbuilt elements); 'trusted_M0' (M0 in the views whose M0 agrees with M1,
    M2 itself elsewhere); 'evidence_M0' (an M1 pixel M0 lacks is removed only where the dense depth shows the
    BIM is not what the view sees: a surface in front or behind, a neighbour view seeing through the BIM
    point, the point under the ground; so M3 never drops M1 for M0's silence); 'auto' = photo_consistency for
    the projected building cloud, evidence_M0 for the surface M0, else M0. All fall back (to M2, or M2
    intersect photo-consistency) in a view whose M0 agrees with M1 below ``m3_min_agreement``."""
    m3_gate_evidence: bool = True
    """With 'evidence_M0': an M1 pixel M0 lacks is also removed where the surface gate
    (``surface_gate_model``) calls it not building. A scaffold 0.4-2 m in front of a facade lies within the
    dense depth's tolerance of the BIM there (``surface_depth_tolerance``, 3 %: 1.5 m at 50 m), so the depth
    alone left 15-20 % scaffold pixels in M3 on the tuning scaffold sites (zoo 7, 19). The call counts only
    where the view's dense depth lies ``m3_gate_depth_tolerance`` in front of the BIM or is missing: the gate's
    mistakes on the building itself (dark windows, doorways) have the BIM's depth there."""
    m3_gate_depth_tolerance: float = Field(0.005, ge=0, lt=1)
    """Relative depth in front of the BIM above which a gate-vetoed M1 pixel is an occluder (see
    ``m3_gate_evidence``; the quick preset's dense depth is good to about 0.2 % of the distance)."""
    m3_min_agreement: float = Field(0.25, ge=0, le=1)
    """IoU of a view's M0 with its M1 below which M0 is not trusted to cut M3 (priors/summary.json has it).
    A safety net for a building cloud that found clutter: a low IoU more often means M1 is wrong (floors
    the BIM has and the site has not built yet), where M0 is what M3 needs."""
    photo_tolerance: float = Field(0.08, gt=0)
    """Photo-consistency: largest mean absolute RGB difference (in [0, 1]) from the median over the views."""
    photo_blur_px: int = Field(5, ge=0)
    """Photo-consistency: Gaussian blur kernel applied before sampling colours (the pose is a pixel or two off)."""
    photo_min_views: int = Field(3, ge=1)
    """Photo-consistency: pixels whose surface point fewer views see are kept (nothing to compare with)."""
    photo_neighbours: int = Field(12, ge=1)
    """Photo-consistency: a view's colours are compared with this many neighbour views (those that see most
    of its BIM surface), so memory does not grow with the survey: a few views are held at a time."""
    superpixel_scale: float = Field(0.5, gt=0)
    """Felzenszwalb scale as a fraction of the image diagonal in pixels (larger = bigger segments)."""
    superpixel_min_size_fraction: float = Field(0.001, ge=0, lt=1)
    """Smallest superpixel as a fraction of the image area."""
    projection_close_factor: float = Field(2.0, ge=0)
    """Closing kernel of the projected-cloud mask, in multiples of the projected point spacing."""
    projection_depth_tolerance: float = Field(3.0, gt=0)
    """Building points further than this many point spacings behind the dense z-buffer are occluded."""
    surface_cell_factor: float = Field(2.0, gt=0)
    """Surface M0: grid cell of the footprint model, in building-cloud point spacings."""
    surface_closing_cells: int = Field(2, ge=0)
    """Surface M0: closing radius (cells) that joins the footprint across facade gaps."""
    surface_depth_tolerance: float = Field(0.03, gt=0, lt=1)
    """Surface M0: a dense depth this much (relative) nearer than the model is an occluder in front."""
    surface_gate_model: str | None = "builtin:zoo_building"
    """Surface M0: an ONNX semantic model (``priors.segmenter: onnx`` contract) that vetoes the surface model's
    pixels it calls not building: occluders the dense stage has no depth for (scaffold tubes, crane lattice)
    and the ground strip a footprint grown by clutter paints. 'builtin:zoo_building' is the 0.9 MB network
    shipped in ``bim_align/priors/weights/`` (trained on the site zoo's tuning split by
    ``scripts/train_zoo_segmenter.py``); a path selects another model (its class map beside it as
    ``<stem>.classes.json``); None: the surface model alone."""
    surface_gate_threshold: UnitFloat = 0.5
    """Surface M0: a pixel stays building unless the gate's building probability is below this."""
    depth_input_size: list[PositiveInt] = Field(
        default_factory=lambda: [518, 518], min_length=2, max_length=2
    )
    """(height, width) of the ONNX depth model's input when dynamic (multiples of 14 for ViT models)."""
    depth_mean: list[UnitFloat] = Field(
        default_factory=lambda: [0.485, 0.456, 0.406], min_length=3, max_length=3
    )
    """Per-channel RGB mean of the depth model's normalisation."""
    depth_std: list[PositiveFloat] = Field(
        default_factory=lambda: [0.229, 0.224, 0.225], min_length=3, max_length=3
    )
    """Per-channel RGB std of the depth model's normalisation."""
    calibration_inlier_threshold: float = Field(0.05, gt=0)
    """RANSAC inlier threshold on inverse depth, relative to the median target inverse depth."""
    calibration_iterations: int = Field(200, ge=1)
    """RANSAC hypotheses per view (seeded)."""

    @field_validator("segmenter")
    @classmethod
    def _registered(cls, v: str) -> str:
        from bim_align.priors.segmentation import SEGMENTERS  # lazy: the registry's module is heavy

        if v != "auto" and v not in SEGMENTERS:
            raise ValueError(f"'{v}' is not a segmenter; use 'auto' or one of {sorted(SEGMENTERS)}")
        return v


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"priors": {}},
    "default": {"priors": {}},
    "paper": {"priors": {}},
}
