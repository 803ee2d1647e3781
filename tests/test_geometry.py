"""bim_align.geometry: the one definition of transform_points, look_at, median_spacing, ransac_plane and umeyama."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import numpy as np
import pytest

from bim_align import geometry
from bim_align.align import sim3
from bim_align.errors import InputError
from bim_align.geometry import look_at, median_spacing, ransac_plane, transform_points, umeyama

ROOT = Path(__file__).resolve().parents[1]


def _similarity(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    return sim3.sim3_matrix(2.5, q, rng.normal(size=3))


def test_transform_points_keeps_the_shape_of_its_input():
    T = _similarity()
    X = np.random.default_rng(1).normal(size=(7, 3))
    Y = transform_points(T, X)
    np.testing.assert_allclose(Y, (T @ np.c_[X, np.ones(7)].T).T[:, :3], atol=1e-12)
    assert transform_points(T, X[0]).shape == (3,)  # one point stays one point, not [1, 3]
    np.testing.assert_allclose(transform_points(T, X[0]), Y[0], atol=1e-12)
    assert transform_points(T, X.reshape(7, 1, 3)).shape == (7, 1, 3)
    assert sim3.apply is transform_points


def test_look_at_points_the_optical_axis_at_the_target_with_image_y_down():
    c, tg = np.array([10.0, -4.0, 6.0]), np.array([0.0, 1.0, 2.0])
    M = look_at(c, tg)
    R = M[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    cam_t = M @ np.r_[tg, 1.0]
    np.testing.assert_allclose(cam_t[:2], 0.0, atol=1e-12)  # the target is on the optical axis
    assert cam_t[2] == pytest.approx(np.linalg.norm(tg - c))  # in front, at its distance
    np.testing.assert_allclose(M @ np.r_[c, 1.0], [0, 0, 0, 1], atol=1e-12)  # the centre is the origin
    above = M @ np.r_[tg + [0, 0, 1.0], 1.0]
    assert above[1] < 0  # world up is image up (OpenCV y down)
    # A different world up turns the image about the optical axis; tuples are accepted.
    My = look_at(tuple(c), tuple(tg), up=(0.0, 1.0, 0.0))
    np.testing.assert_allclose(My[2, :3], R[2], atol=1e-12)
    assert not np.allclose(My[0, :3], R[0])


def test_median_spacing_of_a_grid_and_its_sample():
    g = (
        np.stack(np.meshgrid(np.arange(30), np.arange(30), np.arange(30), indexing="ij"), -1).reshape(-1, 3)
        * 0.25
    )
    assert median_spacing(g) == pytest.approx(0.25)
    assert median_spacing(g, sample=500, seed=3) == pytest.approx(
        0.25
    )  # queries are sampled, the tree is whole
    rng = np.random.default_rng(0)
    P = rng.uniform(size=(30000, 3))
    a, b = median_spacing(P, sample=5000), median_spacing(P, sample=5000)
    assert a == b  # seeded
    assert median_spacing(P, sample=5000, seed=1) != a
    assert median_spacing(P, sample=5000) == pytest.approx(median_spacing(P, sample=30000), rel=0.05)


def test_median_spacing_degenerate_clouds():
    assert median_spacing(np.zeros((0, 3))) == 0.0
    assert median_spacing(np.ones((1, 3))) == 0.0
    assert median_spacing(np.ones((50, 3))) == 0.0  # all coincide: nothing to measure
    # Mostly duplicates: the median distance is 0, the mean non-zero distance stands in.
    P = np.r_[np.zeros((40, 3)), [[1.0, 0, 0], [3.0, 0, 0]]]
    assert median_spacing(P) == pytest.approx(1.5)  # nearest neighbours 1 (of x=1) and 2 (of x=3)


def test_umeyama_recovers_a_similarity_and_rejects_degenerate_pairs():
    T = _similarity(2)
    src = np.random.default_rng(3).normal(size=(20, 3))
    np.testing.assert_allclose(umeyama(src, transform_points(T, src)), T, atol=1e-9)
    assert sim3.umeyama is umeyama
    w = np.r_[np.ones(10), np.zeros(10)]
    dst = transform_points(T, src)
    dst[10:] += 5.0  # zero-weight pairs are ignored
    np.testing.assert_allclose(umeyama(src, dst, weights=w), T, atol=1e-9)
    with pytest.raises(InputError, match="collinear"):
        umeyama(np.outer(np.arange(5.0), [1, 2, 3]), np.outer(np.arange(5.0), [1, 2, 3]))
    with pytest.raises(InputError, match="at least 3"):
        umeyama(src[:2], src[:2])


def _two_slabs(seed: int = 1, n: int = 6000) -> np.ndarray:
    """Two level slabs 3 m apart with equally many points (noise 8 cm) and a third as many outliers."""
    rng = np.random.default_rng(seed)
    lo = np.c_[rng.uniform(-50, 50, (n, 2)), rng.normal(0.0, 0.08, n)]
    hi = np.c_[rng.uniform(-50, 50, (n, 2)), 3.0 + rng.normal(0.0, 0.08, n)]
    return np.vstack([lo, hi, rng.uniform(-50, 50, (n // 3, 3))])


def test_ransac_plane_finds_the_largest_plane_among_outliers():
    rng = np.random.default_rng(0)
    n = 4000
    wall = np.c_[rng.uniform(-10, 10, n), np.full(n, 5.0) + rng.normal(0, 0.02, n), rng.uniform(0, 20, n)]
    P = np.vstack([wall, rng.uniform(-20, 20, (1500, 3))])
    plane, inl = ransac_plane(P, 0.06, 300, seed=3)
    assert abs(np.linalg.norm(plane[:3]) - 1.0) < 1e-9
    assert abs(abs(plane[1]) - 1.0) < 1e-3 and abs(abs(plane[3]) - 5.0) < 0.01
    assert np.all(np.diff(inl) > 0)
    wall_in = np.isin(np.arange(n), inl)
    assert wall_in.mean() > 0.99  # nearly every wall point (noise 2 cm, distance 6 cm)
    assert (len(inl) - wall_in.sum()) < 0.02 * 1500  # few outliers inside the slab


def test_ransac_plane_is_the_same_plane_on_every_call_between_two_near_equal_planes():
    """Two slabs of equal size: the answer depends on the seed only (open3d's segment_plane flips
    between them run to run with a fixed seed, its threads racing)."""
    P = _two_slabs()
    runs = [ransac_plane(P, 0.1, 400, seed=0) for _ in range(4)]
    for plane, inl in runs[1:]:
        np.testing.assert_array_equal(plane, runs[0][0])
        np.testing.assert_array_equal(inl, runs[0][1])
    assert min(abs(runs[0][0][3]), abs(abs(runs[0][0][3]) - 3.0)) < 0.02  # one of the two slabs
    # A scoring sample smaller than the cloud still gives one answer per seed, and one of the slabs.
    a, b = (ransac_plane(P, 0.1, 400, seed=5, score_sample=2000) for _ in range(2))
    np.testing.assert_array_equal(a[1], b[1])
    assert min(abs(a[0][3]), abs(abs(a[0][3]) - 3.0)) < 0.05


def test_ransac_plane_is_refitted_to_its_inliers():
    """A 100 m slab with 5 cm noise: the best triple's plane is tilted by its points' noise (0.01-0.03 deg
    without the refit, which reads as 1-3 cm across the slab); refitted to the inliers it is level."""
    rng = np.random.default_rng(0)
    n = 20000
    slab = np.c_[rng.uniform(-50, 50, (n, 2)), rng.normal(0, 0.05, n)]
    P = np.vstack([slab, rng.uniform(-50, 50, (n // 4, 3))])
    for seed in range(4):
        plane, _ = ransac_plane(P, 0.15, 200, seed=seed)
        assert np.degrees(np.arccos(abs(plane[2]))) < 0.005


def test_ransac_plane_refuses_what_holds_no_plane():
    with pytest.raises(ValueError, match="at least 3 points"):
        ransac_plane(np.zeros((2, 3)), 0.1, 10)
    with pytest.raises(ValueError, match="coincident or collinear"):
        ransac_plane(np.c_[np.arange(10.0), np.zeros(10), np.zeros(10)], 0.1, 10)
    with pytest.raises(ValueError, match="distance"):
        ransac_plane(np.random.default_rng(0).normal(size=(10, 3)), 0.0, 10)


def test_geometry_imports_nothing_above_errors():
    tree = ast.parse((ROOT / "bim_align" / "geometry.py").read_text())
    mods = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)} | {
        a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    }
    assert {m for m in mods if m and m.startswith("bim_align")} == {"bim_align.errors"}


@functools.cache
def _definitions() -> dict[str, list[str]]:
    """Function name (leading underscores dropped) -> the files that define it, over library, tests, benchmarks."""
    out: dict[str, list[str]] = {}
    for folder in ("bim_align", "tests", "benchmarks"):
        for p in sorted((ROOT / folder).rglob("*.py")):
            for n in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
                if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    out.setdefault(n.name.lstrip("_"), []).append(str(p.relative_to(ROOT)))
    return out


@pytest.mark.parametrize("name", geometry.__all__)
def test_each_helper_is_defined_once(name):
    """A search for the helper's ``def`` finds bim_align/geometry.py only."""
    assert _definitions()[name] == ["bim_align/geometry.py"]
