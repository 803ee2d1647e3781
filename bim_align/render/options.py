"""Numerical constants of the 3DGS rasterizer, gathered so tests can smooth the cut-offs."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RasterOptions:
    """Thresholds of 3DGS compositing (Kerbl et al. 2023), shared by every torch-side renderer.

    The defaults are the paper's. Setting ``alpha_min=0`` and ``t_min=0`` makes the image a smooth
    function of the inputs (no contribution is skipped, every Gaussian covers the whole image),
    which is what finite-difference gradient checks need; it is far slower and meant for tests.
    """

    eps2d: float = 0.3
    """Low-pass dilation added to the 2D covariance diagonal, px^2 (so every splat covers ~1 px)."""
    alpha_min: float = 1.0 / 255.0
    """Contributions with alpha below this are skipped (and the per-axis box ends where alpha hits it)."""
    alpha_max: float = 0.99
    """Alpha is clamped here so transmittance never reaches exactly zero."""
    t_min: float = 1e-4
    """A pixel stops at the Gaussian that would take its transmittance below this."""
    sigma_max: float = 80.0
    """Exponent clamp before exp: below about -87 float32 exp hits a slow denormal path."""


DEFAULT_OPTIONS = RasterOptions()
SMOOTH_OPTIONS = RasterOptions(alpha_min=0.0, t_min=0.0)
