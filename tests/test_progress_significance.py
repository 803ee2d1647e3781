"""The deviation rule as a significance test: an element's offset against its own standard error
and the survey's systematic floor (issue 17: 1-5 cm displacements on a cloud with cm noise)."""

from __future__ import annotations

import numpy as np
import pytest

from bim_align.progress.config import ProgressConfig
from bim_align.progress.evidence import offset_fit, offset_significance, systematic_floor
from bim_align.progress.status import classify

NORMALS = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, 1.0]])  # a column: 4 sides, top


def _element(t: np.ndarray, noise: float, rng: np.random.Generator, per_face: int = 80):
    """Signed distances (metres) and normals of a cloud on an element displaced by ``t``."""
    n = np.repeat(NORMALS, per_face, axis=0)
    return n @ t + rng.normal(0.0, noise, len(n)), n


def _fit(t, noise, rng):
    signed, n = _element(np.asarray(t, dtype=np.float64), noise, rng)
    return offset_fit(signed, n, 0.05, floor=0.0025)


def test_standard_error_follows_noise_and_count() -> None:
    rng = np.random.default_rng(0)
    f = _fit([0.02, 0.0, 0.0], 0.01, rng)
    assert f.rank == 3 and f.n_inliers > 380
    np.testing.assert_allclose(f.vector, [0.02, 0.0, 0.0], atol=0.003)
    assert f.sigma == pytest.approx(0.01, rel=0.15)
    # Along x two faces of 80 points constrain it: se = sigma / sqrt(160).
    assert np.sqrt(f.cov[0, 0]) == pytest.approx(0.01 / np.sqrt(160), rel=0.2)


def test_a_2cm_shift_is_significant_over_a_small_floor_not_over_a_large_one() -> None:
    rng = np.random.default_rng(1)
    shifted = _fit([0.02, 0.0, 0.0], 0.01, rng)
    still = _fit([0.0, 0.0, 0.0], 0.01, rng)
    # Survey floor 3 mm per axis: the 2 cm shift stands out, the undisplaced element does not.
    assert offset_significance(shifted, 0.003) < 1e-6
    assert offset_significance(still, 0.003) > 0.01
    # A survey whose elements scatter by 2 cm per axis anyway cannot tell a 2 cm shift from that.
    assert offset_significance(shifted, 0.02) > 0.1
    cfg = ProgressConfig()
    off = float(np.linalg.norm(shifted.vector))
    p = offset_significance(shifted, 0.003)
    assert classify(0.6, 100, 0.9, None, off, 400, 0.01, cfg, p) == "deviating"
    assert classify(0.6, 100, 0.9, None, off, 400, 0.01, cfg, offset_significance(shifted, 0.02)) == "built"
    # Significant but below the 1 cm minimum offset: built.
    tiny = _fit([0.006, 0.0, 0.0], 0.001, rng)
    assert offset_significance(tiny, 0.0005) < 1e-6
    assert classify(0.6, 100, 0.9, None, float(np.linalg.norm(tiny.vector)), 400, 0.01, cfg, 1e-9) == "built"


def test_systematic_floor_measures_the_scatter_the_standard_errors_do_not_explain() -> None:
    rng = np.random.default_rng(2)
    bg = 0.006  # per-axis scatter of where elements stand
    fits = [_fit(rng.normal(0.0, bg, 3), 0.01, rng) for _ in range(60)]
    floor = systematic_floor(fits)
    assert 0.6 * bg < floor < 1.2 * bg
    # Without any scatter the floor is about nothing: the standard errors explain the offsets.
    calm = [_fit(np.zeros(3), 0.01, rng) for _ in range(60)]
    assert systematic_floor(calm) < 0.3 * bg
    # Under the measured floor about one undisplaced element in a thousand would be called deviating.
    p = np.array([offset_significance(f, floor) for f in fits])
    assert np.mean(p <= ProgressConfig().deviation_significance) < 0.05


def test_no_offset_is_never_significant_even_without_noise() -> None:
    f = offset_fit(np.zeros(10), np.tile([1.0, 0, 0], (10, 1)), 0.05, floor=0.001)
    assert f.rank == 1 and f.sigma == 0.0
    assert offset_significance(f, 0.0) == 1.0
