"""The alignment trainer on a ray-cast textured building with exact ground truth (no synthetic survey needed).

The scene: an L-shaped block building with a smooth 3D colour field, photographed by a ring of
cameras; photos, building masks and inverse depth are ray cast (open3d) from the mesh itself, so
the true BIM->scene transform is the identity.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from helpers.geometry import look_at

from bim_align.align.config import TrainConfig
from bim_align.align.gaussians import gaussians_from_mesh, sample_surface
from bim_align.align.refine import refine_alignment
from bim_align.align.sim3 import perturbation
from bim_align.align.trainer import MeshSilhouette, TrainView, ViewBank, lr_at, pyramid_scale, train_phase
from bim_align.cameras import Camera
from bim_align.errors import DivergenceError


def building() -> tuple[np.ndarray, np.ndarray]:
    a = trimesh.creation.box((10, 6, 4))
    a.apply_translation((0, 0, 2))
    b = trimesh.creation.box((4, 6, 7))
    b.apply_translation((3, 4, 3.5))
    m = trimesh.util.concatenate([a, b])
    return np.asarray(m.vertices), np.asarray(m.faces)


def texture(p: np.ndarray) -> np.ndarray:
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    r = 0.5 + 0.25 * np.sin(2.1 * x + 1.3 * y + 0.7) + 0.15 * np.sin(3.3 * z + 0.4 * x)
    g = 0.5 + 0.25 * np.sin(1.7 * y - 2.3 * z + 1.1) + 0.15 * np.sin(2.9 * x - 0.5)
    b = 0.5 + 0.25 * np.sin(2.6 * z + 1.9 * x + 2.0) + 0.15 * np.sin(3.1 * y + 0.2)
    return np.clip(np.stack([r, g, b], 1), 0, 1)


def make_scene(n_views: int = 10, width: int = 80, height: int = 60, seed: int = 0):
    V, F = building()
    sc = o3d.t.geometry.RaycastingScene()
    sc.add_triangles(o3d.core.Tensor(V.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32)))
    rng = np.random.default_rng(seed)
    focal = 70.0 * width / 80
    views = []
    for i in range(n_views):
        ang = 2 * np.pi * i / n_views + rng.uniform(-0.1, 0.1)
        c = np.array([18 * np.cos(ang), 18 * np.sin(ang) + 2, 7 + rng.uniform(-1, 1)])
        K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
        cam = Camera(f"{i:04d}.png", K, look_at(c, (0.5, 1.5, 2.5)), width, height)
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
        hit = sc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))["t_hit"].numpy()
        m = np.isfinite(hit)
        img = np.tile(np.array([0.45, 0.6, 0.85]), (len(hit), 1))
        p = o[m] + d[m] * hit[m, None]
        img[m] = texture(p)
        invd = np.zeros(len(hit))
        invd[m] = 1 / ((p - cam.center) @ cam.R[2])
        views.append(
            TrainView(
                cam,
                img.reshape(height, width, 3).astype(np.float32),
                m.reshape(height, width).astype(np.float32),
                invd.reshape(height, width).astype(np.float32),
            )
        )
    return V, F, views


def reprojection_px(
    T: np.ndarray, views: list[TrainView], pts: np.ndarray, ref: np.ndarray | None = None
) -> float:
    """Mean over views of the RMSE (px) between BIM points placed by T and by the truth ``ref``."""
    ref = np.eye(4) if ref is None else ref
    errs = []
    for v in views:
        a, _ = v.camera.project(pts @ ref[:3, :3].T + ref[:3, 3])
        b, _ = v.camera.project(pts @ T[:3, :3].T + T[:3, 3])
        errs.append(np.sqrt(np.mean(np.sum((a - b) ** 2, 1))))
    return float(np.mean(errs))


@pytest.fixture(scope="module")
def scene():
    torch.set_num_threads(1)
    return make_scene()


def test_lr_schedule_warms_up_then_decays_exponentially() -> None:
    cfg = TrainConfig(iterations=101, lr_start=1e-1, lr_end=1e-2, warmup_steps=10)
    assert lr_at(0, cfg) == pytest.approx(1e-1 / 11)
    assert lr_at(10, cfg) == pytest.approx(1e-1 * 0.1**0.1)
    assert lr_at(50, cfg) == pytest.approx(1e-1 * 0.1**0.5)
    assert lr_at(100, cfg) == pytest.approx(1e-2)
    assert lr_at(100, cfg, lr_scale=0.5) == pytest.approx(5e-3)


def test_pyramid_starts_coarse_and_ends_at_the_image_scale() -> None:
    cfg = TrainConfig(iterations=90, image_scale=0.5, pyramid_levels=3)
    assert [pyramid_scale(s, cfg) for s in (0, 29, 30, 59, 60, 89)] == [0.125, 0.125, 0.25, 0.25, 0.5, 0.5]
    assert pyramid_scale(10, TrainConfig(iterations=90, image_scale=0.5)) == 0.5


def test_view_bank_scales_intrinsics_and_averages_only_valid_depth(scene) -> None:
    _, _, views = scene
    bank = ViewBank(views)
    half = bank.at(0.5)
    assert (half["width"], half["height"]) == (40, 30)
    K = views[0].camera.K
    np.testing.assert_allclose(half["Ks"][0].numpy(), np.diag([0.5, 0.5, 1.0]) @ K, rtol=1e-6)
    d = half["inv_depth"][0].numpy()
    full = views[0].inv_depth
    # a 2x2 block fully on the building averages its four values; one off the building stays 0
    i, j = np.argwhere(
        (full[::2, ::2] > 0) & (full[1::2, ::2] > 0) & (full[::2, 1::2] > 0) & (full[1::2, 1::2] > 0)
    )[0]
    assert d[i, j] == pytest.approx(full[2 * i : 2 * i + 2, 2 * j : 2 * j + 2].mean(), rel=1e-5)
    assert d[0, 0] == 0.0 and half["depth_median"][0] > 0


def test_mesh_silhouette_reproduces_the_masks_and_follows_the_pose(scene) -> None:
    V, F, views = scene
    sil = MeshSilhouette(V, F)
    cams = [v.camera for v in views[:3]]
    m = sil.masks(cams, np.eye(4))
    for k in range(3):
        assert np.mean(m[k] == views[k].mask) > 0.999
    # moving the mesh by a similarity == casting the moved mesh
    T = perturbation(4, 0.05, 0.5, V.mean(0))
    moved = MeshSilhouette(V @ T[:3, :3].T + T[:3, 3], F).masks(cams, np.eye(4))
    assert np.mean(sil.masks(cams, T) == moved) > 0.999


def test_divergence_restarts_then_raises(scene) -> None:
    V, F, views = scene
    cfg = TrainConfig(
        n_points=500,
        iterations=40,
        views_per_step=1,
        lr_start=3.0,
        lr_end=3.0,
        warmup_steps=0,
        max_restarts=1,
        max_scale_change=1.2,
        early_stop_window=0,
        mask="M0",
    )
    bank = ViewBank(views[:3])
    calls = []
    with pytest.raises(DivergenceError, match="diverged 2 times"):
        train_phase(lambda s: calls.append(s) or gaussians_from_mesh(V, F, np.eye(4), 500, seed=s), bank, cfg)
    assert len(calls) == 2 and calls[0] != calls[1]  # restarted from another seed


def test_early_stop_and_progress_at_the_truth(scene) -> None:
    V, F, views = scene
    cfg = TrainConfig(
        n_points=800,
        iterations=200,
        views_per_step=2,
        lr_start=1e-5,
        lr_end=1e-5,
        warmup_steps=0,
        early_stop_window=5,
        early_stop_tol=1e-3,
        mask="M0",
    )
    seen = []
    res = train_phase(
        lambda s: gaussians_from_mesh(V, F, np.eye(4), 800, seed=s),
        ViewBank(views[:4]),
        cfg,
        progress=lambda step, total, info: seen.append((step, total, info["loss"])),
    )
    assert res.stopped_early and res.steps == 10
    assert [s for s, _, _ in seen] == list(range(1, 11)) and all(t == 200 for _, t, _ in seen)
    assert len(res.history["loss"]) == len(res.history["log_s"]) > 0


def test_converges_from_a_perturbed_start(scene) -> None:
    """5 deg, 5 %, 0.4 m (about 7 px at 320x240) down to well under a pixel at 320x240-equivalent."""
    V, F, views = scene
    pts = sample_surface(V, F, 2000, seed=5).points
    T0 = perturbation(5.0, 0.05, 0.4, pts.mean(0))
    start = reprojection_px(T0, views, pts)
    cfg = TrainConfig(
        n_points=3000,
        iterations=120,
        views_per_step=3,
        lr_start=0.02,
        lr_end=0.002,
        warmup_steps=20,
        mask="M0",
        silhouette_band=4.0,
        lambda_silhouette=30.0,
        early_stop_window=0,
    )
    out = refine_alignment(V, F, T0, views, cfg)
    end = reprojection_px(out.matrix, views, pts)
    assert start > 1.5  # at 80x60
    assert end < 0.25 * start and end < 0.2  # 0.2 px at 80x60 is 0.8 px at 320x240


def test_step_losses_equal_the_values_before_the_loss_dict(scene) -> None:
    """Regression through the whole step objective (rgb + calibrated depth + calibrated silhouette + band).

    The values were printed at commit b6fa12f (before losses.loss_dict) by this same call with a progress
    callback; every term on, one thread, CPU renderer.
    """
    V, F, views = scene
    T0 = perturbation(3.0, 0.03, 0.2, V.mean(0))
    cfg = TrainConfig(
        n_points=600,
        iterations=4,
        views_per_step=2,
        lr_start=0.02,
        lr_end=0.002,
        warmup_steps=0,
        mask="M0",
        silhouette_band=4.0,
        lambda_silhouette=30.0,
        lambda_depth=3.0,
        early_stop_window=0,
    )
    seen = []
    refine_alignment(V, F, T0, views[:4], cfg, progress=lambda s, n, info: seen.append(info))
    before = [
        (1.0697828531265259, 0.3113331198692322, 0.009066588245332241, 0.02437499910593033),
        (1.1888242959976196, 0.28727689385414124, 0.010932466015219688, 0.028958333656191826),
        (0.9906589984893799, 0.2825758457183838, 0.007902701385319233, 0.022812500596046448),
        (1.0269157886505127, 0.22623246908187866, 0.009602773934602737, 0.025729166343808174),
    ]
    assert len(seen) == 4
    for info, (loss, rgb, depth, sil) in zip(seen, before, strict=True):
        assert info["loss"] == pytest.approx(loss, abs=1e-6)
        assert (info["rgb"], info["depth"], info["silhouette"]) == pytest.approx((rgb, depth, sil), abs=1e-6)
        assert info["loss"] == pytest.approx(
            info["rgb"] + 3.0 * info["depth"] + 30.0 * info["silhouette"], rel=1e-5
        )
