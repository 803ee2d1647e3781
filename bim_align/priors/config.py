"""Configs of the masks and depth priors (paper sections 2.4-2.5)."""

from __future__ import annotations

from typing import Literal

from bim_align.configbase import StageConfig

PAPER_BACKGROUND_PROMPTS = ["dirt", "bush", "tree", "car", "sky", "crane", "container", "road", "fence", "metal"]


class PriorsConfig(StageConfig):
    segmenter: Literal["auto", "onnx", "projected_cloud", "synthetic_labels"] = "auto"
    """M0 source: 'auto' = ONNX when a model is configured, else the no-weights projected building cloud."""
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
    beta: float = 0.9
    """Keep an instance mask when more than this fraction of its pixels lie inside M1."""
    depth_source: Literal["auto", "onnx", "dense"] = "auto"
    """Monocular ONNX depth (calibrated) or the dense reconstruction's depth maps."""
    depth_model: str | None = None
    """Path to an ONNX monocular inverse-depth model."""
    min_calibration_points: int = 30
    """Views with fewer visible SfM points are dropped from depth supervision."""
    max_calibration_residual: float = 0.1
    """Views whose robust relative residual exceeds this are dropped."""


PRESETS: dict[str, dict[str, dict]] = {"quick": {"priors": {}}, "default": {"priors": {}}, "paper": {"priors": {}}}
