"""Equations (1)-(3): masked L1 + D-SSIM, inverse-depth L1, and the Gaussian-window SSIM."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bim_align.align.losses import (
    gaussian_window,
    inverse_depth_loss,
    masked_mean,
    rgb_loss,
    ssim,
    ssim_map,
    total_loss,
)


def test_gaussian_window_is_normalised_and_symmetric() -> None:
    w = gaussian_window(11, 1.5, channels=3)
    assert w.shape == (3, 1, 11, 11)
    assert float(w[0].sum()) == pytest.approx(1.0, abs=1e-6)
    assert torch.allclose(w[0, 0], w[0, 0].T) and torch.allclose(w[0, 0], w[0, 0].flip(0))


def test_ssim_identity_and_known_value() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 32, 32, 3, generator=g)
    assert float(ssim(x, x)) == pytest.approx(1.0, abs=1e-6)
    # constant images: SSIM = (2ab + C1) / (a^2 + b^2 + C1) away from the zero-padded border
    a, b = 0.3, 0.6
    m = ssim_map(torch.full((1, 40, 40, 3), a), torch.full((1, 40, 40, 3), b))
    expected = (2 * a * b + 0.01**2) / (a * a + b * b + 0.01**2)
    assert float(m[0, 20, 20]) == pytest.approx(expected, rel=1e-3)
    # noise lowers SSIM
    assert float(ssim(x, (x + 0.2 * torch.rand(x.shape, generator=g)).clamp(0, 1))) < 0.98


def test_masked_l1_counts_only_the_mask() -> None:
    pred = torch.zeros(1, 8, 8, 3)
    tgt = torch.zeros(1, 8, 8, 3)
    tgt[:, :, 4:] = 1.0  # right half differs by 1
    mask = torch.zeros(1, 8, 8)
    mask[:, :, :4] = 1.0
    assert float(rgb_loss(pred, tgt, mask, lambda_dssim=0.0)) == pytest.approx(0.0)
    assert float(rgb_loss(pred, tgt, 1 - mask, lambda_dssim=0.0)) == pytest.approx(1.0)
    assert float(rgb_loss(pred, tgt, None, lambda_dssim=0.0)) == pytest.approx(0.5)
    assert float(masked_mean(torch.ones(1, 8, 8), mask)) == pytest.approx(1.0)


def test_rgb_loss_mixes_l1_and_dssim_with_lambda() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 24, 24, 3, generator=g)
    y = torch.rand(2, 24, 24, 3, generator=g)
    l1 = (x - y).abs().mean(dim=(1, 2, 3))
    d = 1 - ssim_map(x, y).mean(dim=(1, 2))
    np.testing.assert_allclose(rgb_loss(x, y, None, 0.2).numpy(), (0.8 * l1 + 0.2 * d).numpy(), rtol=1e-5)


def test_inverse_depth_loss_ignores_invalid_target_and_normalises() -> None:
    pred = torch.full((1, 4, 4), 0.5)
    tgt = torch.zeros(1, 4, 4)
    tgt[:, :2] = 0.25  # top half valid, bottom invalid (0)
    assert float(inverse_depth_loss(pred, tgt, None)) == pytest.approx(0.25)
    assert float(inverse_depth_loss(pred, tgt, None, normaliser=torch.tensor([0.25]))) == pytest.approx(1.0)
    assert float(inverse_depth_loss(pred, torch.zeros(1, 4, 4), None)) == 0.0


def test_total_loss_is_mean_over_views_of_equation_1() -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.rand(3, 16, 16, 3, generator=g)
    y = torch.rand(3, 16, 16, 3, generator=g)
    dp = torch.rand(3, 16, 16, generator=g)
    dt = torch.rand(3, 16, 16, generator=g) + 0.1
    m = (torch.rand(3, 16, 16, generator=g) > 0.3).float()
    L, parts = total_loss(x, y, m, dp, dt, lambda_rgb=1.0, lambda_depth=0.5, lambda_dssim=0.2)
    per_view = rgb_loss(x, y, m, 0.2) + 0.5 * inverse_depth_loss(dp, dt, m)
    assert float(L) == pytest.approx(float(per_view.mean()), rel=1e-6)
    assert set(parts) == {"rgb", "depth"}
