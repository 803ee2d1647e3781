"""Config of the synthetic construction-site survey generator."""

from __future__ import annotations

from bim_align.configbase import StageConfig


class SynthConfig(StageConfig):
    n_images: int = 24
    """Photos in the survey."""
    width: int = 320
    """Image width in pixels."""
    height: int = 240
    """Image height in pixels."""
    n_correspondences_per_image: int = 8
    """Annotated 2D-3D correspondences per image (at most)."""
    n_pairs: int = 30
    """BIM/as-built 3D pairs for the manual baseline."""
    pair_noise_m: float = 0.02
    """Picking noise of the manual pairs, in metres."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"synth": {"n_images": 24, "width": 320, "height": 240}},
    "default": {"synth": {"n_images": 40, "width": 640, "height": 480}},
    "paper": {"synth": {"n_images": 87, "width": 960, "height": 720}},
}
