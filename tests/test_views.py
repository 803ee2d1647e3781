"""Training views at their working size: decoding to a pixel budget, the uint8 view bank, view selection, depth rescaling."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from helpers.geometry import look_at

import bim_align.io.images as images_mod
from bim_align.align.config import TrainConfig
from bim_align.align.gaussians import gaussians_from_mesh
from bim_align.align.trainer import train_phase
from bim_align.align.views import TrainView, ViewBank, load_views, select_views, visible_points
from bim_align.cameras import Camera
from bim_align.io.images import read_image
from bim_align.priors.depth import read_dense_inverse_depth
from bim_align.reconstruct.dense import read_depth_map


def photo(w: int, h: int) -> np.ndarray:
    """A smooth colour pattern (RGB uint8): area-downscaling it and reduced JPEG decoding agree."""
    u, v = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    rgb = np.stack(
        [0.5 + 0.4 * np.sin(6 * u), 0.5 + 0.4 * np.cos(5 * v), 0.5 + 0.3 * np.sin(4 * (u + v))], -1
    )
    return (rgb * 255).astype(np.uint8)


def write_rgb(path: Path, rgb: np.ndarray) -> Path:
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 95])
    return path


@pytest.fixture
def imread_flags(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    seen: list[int] = []
    real = cv2.imread

    def spy(path: str, flags: int = cv2.IMREAD_COLOR) -> np.ndarray | None:
        seen.append(flags)
        return real(path, flags)

    monkeypatch.setattr(images_mod.cv2, "imread", spy)
    return seen


def test_jpeg_is_decoded_reduced_straight_to_the_budget(tmp_path: Path, imread_flags: list[int]) -> None:
    full = photo(800, 600)
    p = write_rgb(tmp_path / "a.jpg", full)
    img = read_image(p, max_long_side=200)
    assert img.shape == (150, 200, 3) and img.dtype == np.uint8
    assert imread_flags == [cv2.IMREAD_REDUCED_COLOR_4]  # 200x150 exactly: 1/4 DCT scale, no full decode
    ref = cv2.resize(full, (200, 150), interpolation=cv2.INTER_AREA)
    assert np.abs(img.astype(int) - ref).mean() < 4  # the same picture (RGB order kept)
    imread_flags.clear()
    assert read_image(p, (300, 225)).shape == (225, 300, 3)
    assert imread_flags == [cv2.IMREAD_REDUCED_COLOR_2]  # 1/4 would be 200x150 < 300x225
    imread_flags.clear()
    assert read_image(p, (1000, 750)).shape == (750, 1000, 3)  # upscaling needs the full decode
    assert imread_flags == [cv2.IMREAD_COLOR]


def test_non_jpeg_is_decoded_whole_then_resized(tmp_path: Path, imread_flags: list[int]) -> None:
    p = tmp_path / "a.png"
    cv2.imwrite(str(p), photo(400, 300))
    assert read_image(p, max_long_side=100).shape == (75, 100, 3)
    assert imread_flags == [cv2.IMREAD_COLOR]


def ring_cameras(n: int, w: int = 64, h: int = 48, radius: float = 12.0) -> dict[str, Camera]:
    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    cams = {}
    for i in range(n):
        a = 2 * np.pi * i / n
        c = np.array([radius * np.cos(a), radius * np.sin(a), 2.0])
        cams[f"{i:03d}.jpg"] = Camera(f"{i:03d}.jpg", K.copy(), look_at(c, (0, 0, 2.0)), w, h)
    return cams


def test_view_bank_holds_uint8_and_moves_only_the_sampled_views() -> None:
    cams = ring_cameras(6)
    views = []
    for i, cam in enumerate(cams.values()):
        img = photo(64, 48).astype(np.float32) / 255.0
        mask = np.zeros((48, 64), np.float32)
        mask[10:30, 5 + i : 40] = 1.0
        views.append(TrainView(cam, img, mask, np.full((48, 64), 0.1, np.float32)))
    bank = ViewBank(views)
    data = bank.at(0.5)
    assert data["images"].host.dtype == torch.uint8 and data["masks"].host.dtype == torch.uint8
    assert data["images"].shape == (6, 24, 32, 3)
    assert bank.host_bytes() == 6 * 24 * 32 * (3 + 1 + 4)
    got = data["images"][torch.tensor([1, 4])]
    assert got.dtype == torch.float32 and got.shape == (2, 24, 32, 3)
    ref = cv2.resize(views[4].image, (32, 24), interpolation=cv2.INTER_AREA)
    np.testing.assert_allclose(got[1].numpy(), ref, atol=1 / 255 + 1e-6)
    assert data["images"].moved == 2 and data["masks"].moved == 0

    # a training phase moves K views per step, never the whole bank
    V, F = trimesh.creation.box((3, 3, 3)).vertices, trimesh.creation.box((3, 3, 3)).faces
    V = np.asarray(V) + [0, 0, 2.0]

    def fake_render(means, quats, scales, opacities, colors, viewmats, Ks, width, height, **_):
        c = viewmats.shape[0]
        s = torch.sigmoid(means.mean() + colors.mean())
        return (
            s * torch.ones(c, height, width, 3),
            s * torch.ones(c, height, width),
            0.5 * torch.ones(c, height, width),
        )

    cfg = TrainConfig(
        n_points=100,
        iterations=5,
        views_per_step=2,
        image_scale=0.5,
        pyramid_levels=1,
        early_stop_window=0,
        mask="M0",
        lambda_silhouette=0.0,
    )
    bank = ViewBank(views)
    res = train_phase(
        lambda s: gaussians_from_mesh(V, np.asarray(F), np.eye(4), 100, seed=s),
        bank,
        cfg,
        render_fn=fake_render,
    )
    data = bank.at(0.5)
    assert res.steps == 5
    assert data["images"].moved == 5 * 2 and data["masks"].moved == 5 * 2


def test_load_views_reads_no_pixels_and_the_bank_decodes_at_the_render_size(
    tmp_path: Path, imread_flags: list[int]
) -> None:
    cams = {n: c.scaled(12.5) for n, c in ring_cameras(3).items()}  # 800x600 photos
    for n in cams:
        write_rgb(tmp_path / n, photo(800, 600))
    views, notes = load_views(cams, tmp_path, max_long_side=400)
    assert imread_flags == [] and notes == []
    assert all(v.image is None and (v.camera.width, v.camera.height) == (400, 300) for v in views)
    np.testing.assert_allclose(views[0].camera.K[0, 0], cams[views[0].camera.name].K[0, 0] / 2)
    data = ViewBank(views).at(0.5)  # 200x150: a quarter of the photo
    assert (data["width"], data["height"]) == (200, 150)
    assert imread_flags == [cv2.IMREAD_REDUCED_COLOR_4] * 3


def test_select_views_covers_the_building_cloud() -> None:
    cams = ring_cameras(24)
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 2 * np.pi, 3000)
    cloud = np.stack([3 * np.cos(a), 3 * np.sin(a), rng.uniform(0.5, 3.5, 3000)], 1)  # a round tower
    seen_by_all = np.zeros(len(cloud), bool)
    for c in cams.values():
        seen_by_all[visible_points(c, cloud)] = True
    assert seen_by_all.all()
    picked = select_views(cams, cloud, 6)
    assert len(picked) == 6 and len(set(picked)) == 6
    covered = np.zeros(len(cloud), bool)
    for n in picked:
        covered[visible_points(cams[n], cloud)] = True
    assert covered.mean() == 1.0
    # the first six views along the flight (one side of the ring) leave the far side unseen
    first = np.zeros(len(cloud), bool)
    for n in sorted(cams)[:6]:
        first[visible_points(cams[n], cloud)] = True
    assert first.mean() < 0.9
    assert select_views(cams, cloud, 30) == sorted(cams)  # under the cap: all of them


def test_load_views_caps_the_views_with_a_note(tmp_path: Path) -> None:
    cams = ring_cameras(10)
    for n in cams:
        write_rgb(tmp_path / n, photo(64, 48))
    views, notes = load_views(cams, tmp_path, max_views=4, cover_points=np.zeros((0, 3)))
    assert len(views) == 4 and any("4 of 10 views kept" in n for n in notes)


def plane_z(cam: Camera) -> np.ndarray:
    """z-depth of the plane z_cam = 5 + 0.02 u (in pixels of ``cam``) at the pixel centres."""
    u = np.arange(cam.width) + 0.5
    return np.tile(5.0 + 0.02 * u * (64 / cam.width), (cam.height, 1)).astype(np.float32)


def test_depth_stored_at_another_size_is_rescaled_to_the_reader(tmp_path: Path) -> None:
    full = ring_cameras(1)["000.jpg"]  # 64x48
    small = full.scaled(0.5)  # the dense stage's working size, 32x24
    np.save(tmp_path / "z.npy", plane_z(small))
    z = read_depth_map(tmp_path / "z.npy", full)
    assert z.shape == (48, 64)
    # nearest with pixel centres kept: target pixel x reads source pixel x // 2, whose centre is 0.5 px away
    np.testing.assert_allclose(z, plane_z(small)[np.arange(48)[:, None] // 2, np.arange(64)[None] // 2])
    assert np.abs(z - plane_z(full)).max() <= 0.02 * 0.5 + 1e-6
    inv = read_dense_inverse_depth(tmp_path / "z.npy", (48, 64))
    np.testing.assert_allclose(inv, 1 / z, rtol=1e-6)

    # a training view whose inverse depth is stored at twice its render size: area-averaged, exact for the plane
    big = full.scaled(2.0)
    np.save(tmp_path / "000.npy", 1.0 / plane_z(big))
    write_rgb(tmp_path / "000.jpg", photo(64, 48))
    views, _ = load_views({"000.jpg": full}, tmp_path, depth_dir=tmp_path)
    d = ViewBank(views).at(1.0)["inv_depth"][0].numpy()
    u = np.arange(64) + 0.5
    want = np.tile(1 / (5.0 + 0.02 * u), (48, 1))
    np.testing.assert_allclose(d, want, rtol=1e-4)
