"""Config of evaluation, overlays and reports."""

from __future__ import annotations

from bim_align.configbase import StageConfig


class EvaluateConfig(StageConfig):
    overlay_max_images: int = 12
    """Photos that get overlays (spread across the survey)."""
    contact_sheet_views: int = 4
    """Views shown in the all-stages contact sheet."""
    edge_angle_deg: float = 30.0
    """Dihedral angle above which a mesh edge is drawn as a feature edge."""


PRESETS: dict[str, dict[str, dict]] = {"quick": {"evaluate": {}}, "default": {"evaluate": {}}, "paper": {"evaluate": {}}}
