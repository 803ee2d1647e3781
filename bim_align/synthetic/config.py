"""Config of the synthetic construction-site survey generator."""

from __future__ import annotations

from pydantic import Field

from bim_align.configbase import StageConfig


class SynthConfig(StageConfig):
    n_images: int = Field(24, ge=4)
    """Photos in the survey."""
    width: int = Field(320, ge=64)
    """Image width in pixels."""
    height: int = Field(240, ge=48)
    """Image height in pixels."""
    n_correspondences_per_image: int = Field(8, ge=0)
    """Annotated 2D-3D correspondences per image (at most)."""
    n_pairs: int = Field(30, ge=0)
    """BIM/as-built 3D pairs for the manual baseline."""
    pair_noise_m: float = Field(0.02, ge=0)
    """Picking noise of the manual pairs, in metres."""
    hfov_deg: float = Field(60.0, gt=10.0, lt=120.0)
    """Horizontal field of view of the survey camera."""
    orbit_fraction: float = Field(0.875, gt=0.0, le=1.0)
    """Share of the photos on the oblique orbit; the rest fly straight passes."""
    elevation_deg: float = Field(38.0, gt=0, lt=90)
    """Orbit elevation above the building centre (oblique UAV views)."""
    pass_elevation_step_deg: float = Field(12.0, ge=0, lt=90)
    """How much steeper the passes look than the orbit (kept under ~15 deg so they link)."""
    supersample: int = Field(2, ge=1, le=4)
    """Colour rays per pixel along each axis (anti-aliasing)."""
    atlas_size: int = Field(2048, ge=256)
    """Side of the building and ground texture atlases, in pixels (clutter gets half)."""
    jpeg_quality: int = Field(92, ge=50, le=100)
    """JPEG quality of the photos."""
    noise_sigma: float = Field(1.5, ge=0)
    """Sensor noise, in 8-bit grey levels."""
    exposure_jitter: float = Field(0.08, ge=0, lt=1)
    """Per-photo exposure gain varies uniformly within 1 +- this."""
    deviation_sigma_m: float = Field(0.008, ge=0)
    """As-built deviation of each element from the BIM (rigid offset), standard deviation in metres."""
    visibility_tol_rel: float = Field(0.0015, gt=0)
    """A feature is visible if its pixel's ray hits the building within this share of the building diagonal."""
    disc_px: float = Field(3.0, ge=0)
    """Radius of the disc of pixels around a feature that must also see the building (at 320 px width; scales)."""
    disc_depth_rel: float = Field(0.03, gt=0)
    """Those disc pixels must be within this relative depth of the feature (keeps off silhouettes)."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"synth": {"n_images": 24, "width": 320, "height": 240, "orbit_fraction": 0.875}},
    "default": {"synth": {"n_images": 40, "width": 640, "height": 480, "orbit_fraction": 0.7}},
    "paper": {"synth": {"n_images": 87, "width": 960, "height": 720}},
}
