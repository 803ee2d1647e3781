"""Sim(3) helpers against known transforms and against pycolmap's Umeyama."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from helpers.geometry import look_at_camera

from bim_align.align import sim3
from bim_align.cameras import Camera
from bim_align.errors import InputError


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_sim3(rng: np.random.Generator) -> np.ndarray:
    return sim3.sim3_matrix(np.exp(rng.uniform(-3, 3)), random_rotation(rng), rng.normal(scale=50, size=3))


def test_compose_decompose_invert_roundtrip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        s, R, t = np.exp(rng.uniform(-4, 4)), random_rotation(rng), rng.normal(size=3) * 10
        T = sim3.sim3_matrix(s, R, t)
        s2, R2, t2 = sim3.decompose_sim3(T)
        assert s2 == pytest.approx(s, rel=1e-12)
        np.testing.assert_allclose(R2, R, atol=1e-12)
        np.testing.assert_allclose(t2, t, atol=1e-12)
        X = rng.normal(size=(50, 3))
        np.testing.assert_allclose(X @ (s * R).T + t, sim3.apply(T, X), atol=1e-9)
        np.testing.assert_allclose(sim3.apply(sim3.invert_sim3(T), sim3.apply(T, X)), X, atol=1e-8)
        np.testing.assert_allclose(sim3.compose(T, sim3.invert_sim3(T)), np.eye(4), atol=1e-9)


def test_decompose_rejects_reflection():
    with pytest.raises(ValueError):
        sim3.decompose_sim3(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_rotation_angle_deg_known_angles():
    def rz(a):
        c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    assert sim3.rotation_angle_deg(rz(37.0), np.eye(3)) == pytest.approx(37.0, abs=1e-9)
    assert sim3.rotation_angle_deg(rz(170.0), rz(-170.0)) == pytest.approx(20.0, abs=1e-9)
    assert sim3.rotation_angle_deg(rz(180.0)) == pytest.approx(180.0, abs=1e-6)
    assert sim3.rotation_angle_deg(sim3.sim3_matrix(3.0, rz(12.0), [1, 2, 3])) == pytest.approx(
        12.0, abs=1e-9
    )


def test_umeyama_exact_and_matches_pycolmap():
    rng = np.random.default_rng(1)
    for _ in range(10):
        T = random_sim3(rng)
        src = rng.normal(size=(40, 3)) * rng.uniform(0.1, 100)
        dst = sim3.apply(T, src)
        np.testing.assert_allclose(sim3.umeyama(src, dst), T, rtol=1e-8, atol=1e-6 * np.abs(T).max())
        noisy = dst + rng.normal(scale=0.01 * np.abs(dst).std(), size=dst.shape)
        ours = sim3.umeyama(src, noisy)
        ref = pycolmap.estimate_sim3d(src, noisy)
        assert ref is not None
        ref44 = np.vstack([np.asarray(ref.matrix()), [0.0, 0.0, 0.0, 1.0]])  # pycolmap gives 3x4
        np.testing.assert_allclose(ours, ref44, rtol=1e-6, atol=1e-6 * np.abs(T).max())


def test_umeyama_without_scale_is_rigid_and_rejects_degenerate():
    rng = np.random.default_rng(2)
    R, t = random_rotation(rng), rng.normal(size=3)
    src = rng.normal(size=(30, 3))
    T = sim3.umeyama(src, src @ R.T + t, with_scale=False)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-10)
    np.testing.assert_allclose(T[:3, 3], t, atol=1e-10)
    with pytest.raises(InputError):
        sim3.umeyama(src[:2], src[:2])
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    with pytest.raises(InputError, match="collinear"):
        sim3.umeyama(line, line * 2)


def _arc_cameras(n: int, arc_deg: float) -> dict[str, Camera]:
    """Cameras on a shallow arc around a building at the origin, looking at it."""
    cams = {}
    for i, a in enumerate(np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n))):
        c = np.array([40 * np.cos(a), 40 * np.sin(a), 15.0])
        cams[f"{i:04d}.jpg"] = look_at_camera(f"{i:04d}.jpg", c, np.array([0.0, 0.0, 5.0]))
    return cams


def test_transform_camera_projects_identically():
    rng = np.random.default_rng(3)
    T = random_sim3(rng)
    cam = _arc_cameras(1, 0)["0000.jpg"]
    X = rng.normal(size=(20, 3)) * 3 + np.array([0, 0, 5.0])
    uv, z = cam.project(X)
    cam2 = sim3.transform_camera(cam, T)
    uv2, z2 = cam2.project(sim3.apply(T, X))
    np.testing.assert_allclose(uv2, uv, atol=1e-6)
    np.testing.assert_allclose(z2, z * sim3.decompose_sim3(T)[0], rtol=1e-9)


def test_fit_sim3_cameras_exact_noisy_and_outlier():
    rng = np.random.default_rng(4)
    world = _arc_cameras(12, 20.0)  # a shallow arc: centres alone are nearly collinear
    T_true = random_sim3(rng)  # world -> "sfm"
    sfm = {n: sim3.transform_camera(c, T_true) for n, c in world.items()}
    T = sim3.fit_sim3_cameras(sfm, world)
    np.testing.assert_allclose(sim3.compose(T, T_true), np.eye(4), atol=1e-7)

    # Noise on the SfM poses (0.2 deg, 5 cm at a 40 m range) and one grossly wrong camera.
    noisy = {}
    for i, (n, c) in enumerate(world.items()):
        dR = sim3.project_to_so3(np.eye(3) + np.cross(np.eye(3), rng.normal(scale=np.radians(0.2), size=3)))
        M = c.cam_from_world.copy()
        M[:3, :3] = dR @ M[:3, :3]
        M[:3, 3] = -M[:3, :3] @ (c.center + rng.normal(scale=0.05, size=3))
        if i == 5:
            M[:3, 3] = -M[:3, :3] @ (c.center + np.array([8.0, -5.0, 3.0]))
        noisy[n] = sim3.transform_camera(Camera(n, c.K, M, c.width, c.height), T_true)
    T = sim3.fit_sim3_cameras(noisy, world)
    err = sim3.sim3_difference(T, sim3.invert_sim3(T_true))
    assert err["rotation_deg"] < 0.3
    assert abs(err["scale_ratio"] - 1) < 0.01
    # Reprojection of the building through the fitted frame change stays within a couple of px.
    X = rng.normal(size=(200, 3)) * 4 + np.array([0, 0, 5.0])
    Xs = sim3.apply(T_true, X)
    for n, c in world.items():
        if n == "0005.jpg":
            continue
        uv_true, _ = c.project(X)
        uv_fit, _ = c.project(sim3.apply(T, Xs))
        assert np.abs(uv_fit - uv_true).max() < 3.0


def test_fit_sim3_cameras_needs_common_cameras():
    cams = _arc_cameras(3, 20.0)
    with pytest.raises(InputError, match="in common"):
        sim3.fit_sim3_cameras(cams, {"other.jpg": cams["0000.jpg"]})
