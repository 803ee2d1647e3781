"""Config of evaluation, overlays and reports."""

from __future__ import annotations

from pydantic import Field

from bim_align.configbase import StageConfig


class EvaluateConfig(StageConfig):
    overlay_max_images: int = Field(12, ge=0)
    """Photos that get overlays (spread across the survey)."""
    contact_sheet_views: int = Field(4, ge=0)
    """Views shown in the all-stages contact sheet."""
    edge_angle_deg: float = Field(30.0, ge=0, le=180)
    """Dihedral angle above which a mesh edge is drawn as a feature edge."""
    overlay_max_side: int = Field(1600, ge=64)
    """Overlays are drawn at most this many pixels on the photo's long side (photos are downscaled)."""
    occlusion_tolerance: float = Field(0.01, ge=0)
    """An edge sample is hidden when the z-buffer is nearer by more than this fraction of its depth."""
    occlusion_window_px: int = Field(1, ge=0)
    """Half-size of the z-buffer window whose farthest depth an edge sample is tested against."""
    min_run_px: int = Field(6, ge=0)
    """Visible runs shorter than this are dropped (stubs of hidden edges at a visible vertex)."""
    line_px: float = Field(2.0, gt=0)
    """Overlay line width in pixels per 1000 pixels of the drawn image's long side (at least 1 px)."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"evaluate": {}},
    "default": {"evaluate": {}},
    "paper": {"evaluate": {}},
}
