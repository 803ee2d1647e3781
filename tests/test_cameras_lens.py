"""Lens models through pycolmap (bim_align.cameras): round trips, OpenCV agreement, whole-image resampling."""

from __future__ import annotations

import cv2
import numpy as np
import pycolmap
import pytest

from bim_align.cameras import Camera, distort_image, undistort_image
from bim_align.errors import InputError

W, H, F = 640, 480, 500.0
K = np.array([[F, 0, W / 2], [0, F * 1.01, H / 2], [0, 0, 1]])
# Visible distortion for every perspective COLMAP model (extra parameters in the model's order).
EXTRA = {
    "SIMPLE_PINHOLE": [],
    "PINHOLE": [],
    "SIMPLE_RADIAL": [-0.15],
    "RADIAL": [-0.15, 0.02],
    "OPENCV": [-0.15, 0.02, 1e-3, -2e-3],
    "FULL_OPENCV": [-0.15, 0.02, 1e-3, -2e-3, 0.01, 0.05, 0.01, 0.002],
    "OPENCV_FISHEYE": [0.05, -0.01, 0.002, 0.0],
    "SIMPLE_RADIAL_FISHEYE": [0.05],
    "RADIAL_FISHEYE": [0.05, -0.01],
    "THIN_PRISM_FISHEYE": [0.05, -0.01, 1e-3, -1e-3, 0.002, 0.0, 1e-3, -1e-3],
    "RAD_TAN_THIN_PRISM_FISHEYE": [0.05, -0.01, 0.002, 0.0, 0.0, 0.0, 1e-3, -1e-3, 1e-3, -1e-3, 1e-4, 1e-4],
    "FOV": [0.3],
    "SIMPLE_DIVISION": [-0.1],
    "DIVISION": [-0.1],
    "EUCM": [0.3, 1.0],
    "SIMPLE_FISHEYE": [],
    "FISHEYE": [],
}


def lens_camera(
    model: str,
    extra: list[float],
    K: np.ndarray = K,
    width: int = W,
    height: int = H,
    cam_from_world: np.ndarray | None = None,
) -> Camera:
    c = pycolmap.Camera.create_from_model_name(1, model, float(K[0, 0]), width, height)
    p = np.asarray(c.params, float)
    p[c.extra_params_idxs()] = extra
    cam = Camera(
        "x.jpg",
        K.copy(),
        np.eye(4) if cam_from_world is None else cam_from_world,
        width,
        height,
        model,
        p.tolist(),
    )
    cam.params = [float(v) for v in cam.colmap().params]  # focal/principal point as in K
    return cam


@pytest.mark.parametrize("model", sorted(EXTRA))
def test_project_and_rays_round_trip_for_every_model(model):
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0]
    pose[:3, 3] = [0.3, -0.1, 2.0]
    cam = lens_camera(model, EXTRA[model], cam_from_world=pose)
    rng = np.random.default_rng(0)
    pix = rng.uniform([0, 0], [W, H], (500, 2))
    o, d = cam.rays_photo(pix)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    uv, z = cam.project_photo(o + rng.uniform(1, 6, (500, 1)) * d)
    assert (z > 0).all()
    assert np.abs(uv - pix).max() < 1e-6
    # distort / undistort_points are the same lens between the pinhole image of K and the photo
    assert np.abs(cam.distort(cam.undistort_points(pix)) - pix).max() < 1e-6
    if cam.has_distortion:
        # the lens is visible: a pinhole projection of the same rays lands elsewhere
        assert np.abs(cam.project(o + d)[0] - pix).max() > 1.0
    else:
        assert model in ("PINHOLE", "SIMPLE_PINHOLE")
        assert np.allclose(cam.project(o + d)[0], pix)


@pytest.mark.parametrize("model", ["OPENCV", "FULL_OPENCV", "RADIAL", "SIMPLE_RADIAL"])
def test_lens_models_agree_with_opencv(model):
    """pycolmap's OPENCV / FULL_OPENCV (rational) / RADIAL are OpenCV's projectPoints models."""
    extra = EXTRA[model]
    coeffs = (extra + [0.0, 0.0])[:2] + [0.0, 0.0] if "RADIAL" in model else extra  # k1, k2, p1, p2
    cam = lens_camera(model, extra, K=np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]))
    rng = np.random.default_rng(1)
    X = np.c_[rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)] * rng.uniform(1, 4, (200, 1))
    ref, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), cam.K, np.asarray(coeffs, float))
    uv, _ = cam.project_photo(X)
    assert np.abs(uv - ref.reshape(-1, 2)).max() < 1e-6
    assert np.abs(cam.project(X)[0] - ref.reshape(-1, 2)).max() > 5  # the coefficients are not negligible


def test_points_beyond_the_lens_field_are_not_folded_back_into_the_photo():
    cam = lens_camera("OPENCV", [-0.15, 0, 0, 0])
    # r_d = r (1 - 0.15 r^2) peaks at r = 1.49: r = 2 would land at r_d = 0.8, inside the photo
    uv, z = cam.project_photo(np.array([[0.5, 0, 1.0], [2.0, 0, 1.0], [0, 0, -1.0]]))
    assert np.isfinite(uv[0]).all() and np.isnan(uv[1:]).all()
    assert np.allclose(z, [1, 1, -1])
    assert np.isnan(cam.distort(np.array([[W / 2 + 2.0 * F, H / 2]]))).all()


def test_undistort_image_matches_pycolmaps_undistorter():
    """Our remap and COLMAP's undistorter give the same pinhole image (target: COLMAP's camera)."""
    cam = lens_camera("OPENCV", [-0.15, 0.02, 1e-3, -2e-3])
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    img = (127 + 60 * np.sin(u / 23.0) * np.cos(v / 17.0) + 40 * np.sin((u + v) / 41.0)).astype(np.uint8)
    rgb = np.dstack([img, img[::-1], img[:, ::-1]])
    bitmap, pc = pycolmap.undistort_image(
        pycolmap.UndistortCameraOptions(), pycolmap.Bitmap.from_array(rgb), cam.colmap()
    )
    ref = bitmap.to_array().astype(np.float32)
    target = Camera(
        "x.jpg", pc.calibration_matrix(), np.eye(4), pc.width, pc.height, "PINHOLE", list(pc.params)
    )
    ours = undistort_image(rgb, cam, target).astype(np.float32)
    assert ours.shape == ref.shape
    inner = (slice(8, -8), slice(8, -8))
    assert np.abs(ours[inner] - ref[inner]).mean() < 1.0  # grey levels; bilinear both, rounding differs


def test_undistort_image_moves_a_dot_to_the_pinhole_projection():
    K2 = np.array([[200.0, 0, 160], [0, 200.0, 120], [0, 0, 1]])
    cam = Camera("a", K2, np.eye(4), 320, 240, "SIMPLE_RADIAL", [200.0, 160.0, 120.0, -0.15])
    ray = np.array([[0.5, 0.35, 1.0]])
    distorted = cam.project_photo(ray)[0][0]
    img = np.zeros((240, 320), np.uint8)
    cv2.circle(img, (int(distorted[0]), int(distorted[1])), 3, 255, -1)
    und = undistort_image(img, cam)
    v, u = np.nonzero(und > 128)
    expect = (K2 @ ray[0])[:2]
    assert np.hypot(u.mean() + 0.5 - expect[0], v.mean() + 0.5 - expect[1]) < 1.5
    assert np.hypot(*(distorted - expect)) > 5  # the distortion was real
    # a pinhole camera passes through, and the pinhole target is the same K
    assert undistort_image(img, cam.pinhole()) is img
    assert cam.pinhole().model == "PINHOLE" and np.array_equal(cam.pinhole().K, cam.K)


def test_distort_image_puts_a_pinhole_map_back_on_the_photo():
    cam = lens_camera("OPENCV", [-0.15, 0.02, 0, 0])
    u, _ = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    ramp = u.astype(np.float32)  # value = the pinhole u coordinate
    photo = distort_image(ramp, cam, nearest=False)
    pix = np.array([[100.5, 80.5], [320.5, 240.5], [600.5, 400.5]])
    expect = cam.undistort_points(pix)[:, 0]
    got = photo[pix[:, 1].astype(int), pix[:, 0].astype(int)]
    assert np.abs(got - expect).max() < 0.01
    # undistorting the photo-grid map again gives the ramp back inside the image
    back = undistort_image(photo, cam)
    assert np.abs(back[40:-40, 40:-40] - ramp[40:-40, 40:-40]).max() < 0.05
    with pytest.raises(InputError, match="scaled"):
        distort_image(ramp[::2, ::2], cam)


def test_scaled_camera_keeps_its_lens():
    cam = lens_camera("FULL_OPENCV", EXTRA["FULL_OPENCV"])
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (W // 2, H // 2)
    assert np.allclose(half.params[:4], np.asarray(cam.params[:4]) / 2) and half.params[4:] == cam.params[4:]
    X = np.array([[0.3, -0.2, 2.0], [-0.4, 0.25, 3.0]])
    assert np.allclose(half.project_photo(X)[0], 0.5 * cam.project_photo(X)[0], atol=1e-9)


def test_bad_lens_parameters_name_the_camera():
    with pytest.raises(InputError, match="x.jpg.*OPENCV"):
        Camera("x.jpg", K, np.eye(4), W, H, "OPENCV", [F, F, 320, 240, -0.1]).colmap()
    with pytest.raises(InputError, match="unknown COLMAP model"):
        Camera("x.jpg", K, np.eye(4), W, H, "BROWN", [F]).colmap()
    with pytest.raises(InputError, match="pinhole image plane"):
        Camera("x.jpg", K, np.eye(4), W, H, "EQUIRECTANGULAR", [float(W), float(H)]).colmap()


@pytest.mark.parametrize("model", ["OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE"])
def test_resampling_maps_match_the_lens_at_every_pixel(model):
    """The maps are exact every few pixels and interpolated between: still within 0.02 px everywhere."""
    from bim_align.cameras import _cached_maps, _grid

    cam = lens_camera(model, EXTRA[model])
    g = _grid(W, H)
    for kind, exact in (("undistort", cam.distort(g)), ("distort", cam.undistort_points(g))):
        mx, my = _cached_maps(kind, cam, cam.pinhole())
        got = np.stack([mx.ravel(), my.ravel()], 1) + 0.5
        inside = np.isfinite(exact).all(1) & (exact > -1).all(1) & (exact < [W + 1, H + 1]).all(1)
        assert inside.mean() > 0.8
        assert np.abs(got[inside] - exact[inside]).max() < 0.02


@pytest.mark.parametrize("model", ["OPENCV", "FULL_OPENCV", "OPENCV_FISHEYE", "PINHOLE"])
def test_pinhole_cover_holds_every_ray_of_the_photo(model):
    cam = lens_camera(model, EXTRA[model])
    cover = cam.pinhole_cover()
    assert cover.model == "PINHOLE" and cover.width >= W and cover.height >= H
    assert cover.width <= 1.5 * W and cover.height <= 1.5 * H
    rng = np.random.default_rng(2)
    pix = np.r_[rng.uniform([0, 0], [W, H], (300, 2)), [[0, 0], [W, 0], [0, H], [W, H]]]
    o, d = cam.rays_photo(pix)
    uv, _ = cover.project(o + d)
    assert (
        (uv >= -1e-6).all()
        and (uv[:, 0] <= cover.width + 1e-6).all()
        and (uv[:, 1] <= cover.height + 1e-6).all()
    )
    # the cover's pixels are the pinhole pixels of K, shifted
    shift = cover.K[:2, 2] - cam.K[:2, 2]
    assert np.allclose(uv - shift, cam.undistort_points(pix), atol=1e-6)
    if model == "PINHOLE":
        assert (cover.width, cover.height) == (W, H)


def test_photo_grid_in_the_pinhole_image_is_the_lens_at_every_pixel():
    from bim_align.cameras import _grid, photo_grid_pinhole

    cam = lens_camera("OPENCV", EXTRA["OPENCV"])
    g = photo_grid_pinhole(cam)
    assert g.shape == (W * H, 2)
    assert np.abs(g - cam.undistort_points(_grid(W, H))).max() < 0.02
    pin = cam.pinhole()
    assert np.array_equal(photo_grid_pinhole(pin), _grid(W, H))


def test_mvs_views_are_undistorted_pinhole_images_at_mvs_size():
    """reconstruct.mvs.load_view: a photo (also one decoded at half size) becomes the pinhole image at MVS size."""
    from bim_align.reconstruct.config import DenseConfig
    from bim_align.reconstruct.mvs import load_view

    cam = lens_camera("OPENCV", [-0.15, 0.0, 0.0, 0.0])
    ray = np.array([[0.4, 0.3, 1.0]])
    dot = cam.project_photo(ray)[0][0]
    img = np.zeros((H, W, 3), np.uint8)
    cv2.circle(img, (int(dot[0]), int(dot[1])), 4, (255, 255, 255), -1)
    for photo in (img, cv2.resize(img, (W // 2, H // 2), interpolation=cv2.INTER_AREA)):
        view = load_view(photo, cam, DenseConfig(max_image_size=160), (1.0, 10.0))
        assert view.camera.model == "PINHOLE" and (view.camera.width, view.camera.height) == (160, 120)
        v, u = np.nonzero(view.rgb[..., 0] > 100)
        expect = (view.camera.K @ ray[0])[:2]
        assert np.hypot(u.mean() + 0.5 - expect[0], v.mean() + 0.5 - expect[1]) < 0.75
    assert np.hypot(*(dot / 4 - (cam.K @ ray[0])[:2] / 4)) > 2  # the lens moved the dot (at MVS size)


@pytest.mark.parametrize("model", ["OPENCV", "OPENCV_FISHEYE"])
def test_training_views_are_undistorted_through_the_lens_model(tmp_path, model):
    """load_views + view_pixels: a dot of the photo lands at its pinhole pixel (any COLMAP model)."""
    from bim_align.align.views import load_views, view_pixels

    K2 = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    cam = lens_camera(model, EXTRA[model], K=K2, width=320, height=240)
    cam.name = "d.png"
    ray = np.array([[0.35, 0.25, 1.0]])
    dot = cam.project_photo(ray)[0][0]
    img = np.zeros((240, 320, 3), np.uint8)
    cv2.circle(img, (int(dot[0]), int(dot[1])), 3, (255, 255, 255), -1)
    cv2.imwrite(str(tmp_path / "d.png"), img)
    views, _ = load_views({"d.png": cam}, tmp_path)
    assert views[0].camera.model == "PINHOLE" and np.allclose(views[0].camera.K, K2)
    rgb, _, _ = view_pixels(views[0], 320, 240)
    v, u = np.nonzero(rgb[..., 0] > 128)
    expect = (K2 @ ray[0])[:2]
    assert np.hypot(u.mean() + 0.5 - expect[0], v.mean() + 0.5 - expect[1]) < 1.0
    assert np.hypot(*(dot - expect)) > 3  # the lens moved the dot
