"""Equations (1)-(3): masked L1 + D-SSIM, inverse-depth L1, and the Gaussian-window SSIM."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bim_align.align.config import TrainConfig
from bim_align.align.losses import (
    LossInputs,
    gaussian_window,
    inverse_depth_loss,
    loss_dict,
    loss_weights,
    masked_mean,
    rgb_loss,
    ssim,
    ssim_map,
    stage_loss_config,
    weighted_total,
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


def test_total_is_mean_over_views_of_equation_1() -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.rand(3, 16, 16, 3, generator=g)
    y = torch.rand(3, 16, 16, 3, generator=g)
    dp = torch.rand(3, 16, 16, generator=g)
    dt = torch.rand(3, 16, 16, generator=g) + 0.1
    m = (torch.rand(3, 16, 16, generator=g) > 0.3).float()
    cfg = TrainConfig(lambda_rgb=1.0, lambda_depth=0.5, lambda_dssim=0.2)
    w = loss_weights(cfg, depth=True, mesh=False)
    terms = loss_dict(LossInputs(x, y, weight=m, inv_depth=dp, target_inv_depth=dt), w, cfg)
    per_view = rgb_loss(x, y, m, 0.2) + 0.5 * inverse_depth_loss(dp, dt, m)
    assert float(weighted_total(terms, w)) == pytest.approx(float(per_view.mean()), rel=1e-6)
    assert set(terms) == {"rgb", "depth"}


def _fixed_inputs() -> LossInputs:
    g = torch.Generator().manual_seed(2)
    K, H, W = 2, 12, 16
    rgb, tgt = torch.rand(K, H, W, 3, generator=g), torch.rand(K, H, W, 3, generator=g)
    invd = torch.rand(K, H, W, generator=g)
    tgt_d = torch.rand(K, H, W, generator=g) * (torch.rand(K, H, W, generator=g) > 0.2)
    mask = (torch.rand(K, H, W, generator=g) > 0.3).float()
    alpha, mesh_m = torch.rand(K, H, W, generator=g), (torch.rand(K, H, W, generator=g) > 0.5).float()
    mesh_d, target_m = torch.rand(K, H, W, generator=g), (torch.rand(K, H, W, generator=g) > 0.4).float()
    return LossInputs(
        rgb=rgb,
        target_rgb=tgt,
        weight=mask,
        inv_depth=invd,
        target_inv_depth=tgt_d,
        depth_normaliser=torch.tensor([0.4, 0.7]),
        alpha=alpha,
        target_mask=target_m,
        mesh_mask=mesh_m,
        mesh_inv_depth=mesh_d,
    )


def test_step_objective_equals_the_value_before_the_loss_dict() -> None:
    """Regression: the values were computed at commit b6fa12f (before the loss dict) from the same tensors as
    trainer._train_once assembled them then: calibrated depth ``invd - sg(invd - (M m_d + (1 - M) t_d))``,
    ``total_loss(rgb, tgt, mask, calibrated, t_d, 1.0, 3.0, 0.2, normaliser) + 30 * mean((A - sg(A - M) - T)^2)``
    (script kept in the loss-dict commit message)."""
    x = _fixed_inputs()
    cfg = TrainConfig(lambda_rgb=1.0, lambda_depth=3.0, lambda_silhouette=30.0, lambda_dssim=0.2)
    w = loss_weights(cfg, depth=True, mesh=True)
    assert w == {"rgb": 1.0, "depth": 3.0, "silhouette": 30.0}
    terms = loss_dict(x, w, cfg)
    assert float(weighted_total(terms, w)) == pytest.approx(16.18163299560547, abs=1e-6)
    assert float(terms["rgb"]) == pytest.approx(0.4253039062023163, abs=1e-6)
    assert float(terms["depth"]) == pytest.approx(0.30419304966926575, abs=1e-6)
    assert float(terms["silhouette"]) == pytest.approx(0.4947916567325592, abs=1e-6)
    # rgb alone, unweighted (no mask): total_loss(rgb, tgt, None, lambda_depth=0) then
    w_rgb = loss_weights(cfg.model_copy(update={"lambda_depth": 0.0}), depth=True, mesh=False)
    assert float(
        weighted_total(loss_dict(LossInputs(x.rgb, x.target_rgb), w_rgb, cfg), w_rgb)
    ) == pytest.approx(0.4270704984664917, abs=1e-6)


def test_terms_follow_the_config_and_what_the_views_carry() -> None:
    x = _fixed_inputs()
    cfg = TrainConfig(lambda_depth=3.0, lambda_silhouette=30.0)
    assert set(loss_weights(cfg, depth=False, mesh=True)) == {"rgb", "silhouette"}
    assert set(loss_weights(cfg, depth=True, mesh=False)) == {"rgb", "depth"}
    assert loss_weights(
        cfg.model_copy(update={"lambda_silhouette": 0.0, "lambda_rgb": 0.0}), depth=True, mesh=True
    ) == {"depth": 3.0}
    # the depth value comes from the mesh's own depth only when calibrate_depth
    w = {"depth": 1.0}
    raw = float(loss_dict(x, w, cfg.model_copy(update={"calibrate_depth": False}))["depth"])
    cal = float(loss_dict(x, w, cfg)["depth"])
    ref = float(inverse_depth_loss(x.inv_depth, x.target_inv_depth, x.weight, x.depth_normaliser).mean())
    assert raw == pytest.approx(ref) and abs(cal - raw) > 1e-3
    # the calibrated silhouette term's value is the mesh mask's mismatch, its gradient flows into alpha
    alpha = x.alpha.clone().requires_grad_(True)
    sil = loss_dict(
        LossInputs(x.rgb, x.target_rgb, alpha=alpha, mesh_mask=x.mesh_mask, target_mask=x.target_mask),
        {"silhouette": 1.0},
        cfg,
    )["silhouette"]
    assert float(sil.detach()) == pytest.approx(float(((x.mesh_mask - x.target_mask) ** 2).mean()))
    sil.backward()
    assert alpha.grad is not None and float(alpha.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="silhouette"):
        loss_dict(LossInputs(x.rgb, x.target_rgb), {"silhouette": 1.0}, cfg)
    with pytest.raises(ValueError, match="unknown loss terms"):
        loss_dict(x, {"normal": 1.0}, cfg)
    with pytest.raises(ValueError, match="no loss term"):
        weighted_total({}, {})


def test_stage_loss_config_is_the_one_run_time_change() -> None:
    cfg = TrainConfig(mask="M3", lambda_silhouette=30.0, silhouette_with_projected_masks=0.0)
    same, notes = stage_loss_config(cfg, target_masks=True)
    assert same.lambda_silhouette == 30.0 and notes == []
    geo, notes = stage_loss_config(cfg, target_masks=True, geometric_masks=True)
    assert geo.lambda_silhouette == 0.0 and notes == []  # the configured substitute, not a missing mask
    off, notes = stage_loss_config(cfg, target_masks=False, geometric_masks=True)
    assert off.lambda_silhouette == 0.0 and notes == ["silhouette term off: no target masks"]
    off, notes = stage_loss_config(cfg.model_copy(update={"mask": "none"}), target_masks=True)
    assert off.lambda_silhouette == 0.0 and len(notes) == 1
    kept, _ = stage_loss_config(
        cfg.model_copy(update={"silhouette_with_projected_masks": None}),
        target_masks=True,
        geometric_masks=True,
    )
    assert kept.lambda_silhouette == 30.0
