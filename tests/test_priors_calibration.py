"""Depth calibration: a robust affine fit in inverse depth, and the per-view accept/drop rules."""

from __future__ import annotations

import numpy as np
import pytest

from bim_align.cameras import Camera
from bim_align.priors.calibration import calibrate_view, fit_affine_robust, sample_bilinear


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_affine_fit_recovers_scale_and_shift_with_20_percent_outliers(seed):
    rng = np.random.default_rng(seed)
    n = 800
    target = rng.uniform(0.02, 0.2, n)  # 1/z for depths 5..50
    a_true, b_true = 0.37, 0.045
    pred = (target - b_true) / a_true * (1 + rng.normal(0, 0.002, n))  # 0.2 % noise
    out = rng.random(n) < 0.2
    pred[out] = rng.uniform(pred.min(), pred.max(), out.sum())  # gross outliers
    fit = fit_affine_robust(pred, target, seed=seed)
    assert abs(fit.scale / a_true - 1) < 0.01
    assert abs(fit.shift / b_true - 1) < 0.01
    assert fit.n_inliers >= 0.75 * n
    # a plain least-squares fit is far off on the same data: the robustness is what is tested
    A = np.stack([pred, np.ones(n)], 1)
    a_ls, _ = np.linalg.lstsq(A, target, rcond=None)[0]
    assert abs(a_ls / a_true - 1) > 0.05


def _camera() -> Camera:
    K = np.array([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]])
    return Camera("v.jpg", K, np.eye(4), 80, 60)


def test_calibrate_view_accepts_a_good_prediction_and_drops_bad_ones():
    rng = np.random.default_rng(0)
    cam = _camera()
    uv = rng.uniform([2, 2], [78, 58], (200, 2))
    # a prediction map that is affine in the true inverse depth of a slanted plane z = 4 + 16 u / 80
    u, _ = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    zmap = 4 + 16 * u / 80
    X = (
        np.stack([(uv[:, 0] - 40) / 100, (uv[:, 1] - 30) / 100, np.ones(len(uv))], 1)
        * (4 + 16 * uv[:, 0] / 80)[:, None]
    )
    pred = (1 / zmap - 0.01) / 2.5
    c = calibrate_view(pred, cam, X)
    assert c.ok and abs(c.scale - 2.5) < 0.01 * 2.5 and abs(c.shift - 0.01) < 0.01 * 0.01
    assert c.residual < 1e-3

    few = calibrate_view(pred, cam, X[:10], min_points=30)
    assert not few.ok and "too few" in few.reason

    neg = calibrate_view(-pred, cam, X)  # nearer predicted as farther: a broken model
    assert not neg.ok and "non-positive scale" in neg.reason

    noise = calibrate_view(rng.uniform(0, 1, pred.shape), cam, X)
    assert not noise.ok


def test_sample_bilinear_uses_pixel_centres():
    img = np.arange(12, dtype=float).reshape(3, 4)
    v = sample_bilinear(img, np.array([[0.5, 0.5], [1.0, 0.5], [3.5, 2.5], [10, 10]]))
    assert v[0] == 0 and v[1] == pytest.approx(0.5) and v[2] == 11 and np.isnan(v[3])
