"""The learnable Sim(3): pivoted parametrisation, reported matrix, quaternion algebra."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from bim_align.align.sim3_torch import (
    Sim3,
    decompose_similarity,
    quat_multiply,
    quat_to_rotmat,
    rotmat_to_quat,
    similarity_matrix,
)


def test_quaternion_algebra_matches_scipy() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        ra, rb = Rotation.random(random_state=rng), Rotation.random(random_state=rng)
        qa = torch.tensor(np.roll(ra.as_quat(), 1))  # scipy is xyzw
        qb = torch.tensor(np.roll(rb.as_quat(), 1))
        np.testing.assert_allclose(quat_to_rotmat(qa).numpy(), ra.as_matrix(), atol=1e-12)
        np.testing.assert_allclose(
            quat_to_rotmat(quat_multiply(qa, qb)).numpy(), (ra * rb).as_matrix(), atol=1e-12
        )
        q = rotmat_to_quat(ra.as_matrix())
        np.testing.assert_allclose(quat_to_rotmat(torch.tensor(q)).numpy(), ra.as_matrix(), atol=1e-12)


def test_matrix_equals_applied_transform_about_pivot() -> None:
    pivot = np.array([120.0, -40.0, 7.0])  # far from the origin, like an SfM frame
    sim = Sim3(pivot, radius=5.0, dtype=torch.float64)
    with torch.no_grad():
        sim.log_s.fill_(np.log(1.07))
        sim.q.copy_(torch.tensor([0.98, 0.1, -0.05, 0.15]))
        sim.t.copy_(torch.tensor([0.1, -0.2, 0.05]))
    sim.renormalize_()
    X = torch.tensor(np.random.default_rng(1).normal(size=(50, 3)) * 5 + pivot)
    Y = sim.apply_points(X).detach().numpy()
    T = sim.matrix()
    np.testing.assert_allclose(X.numpy() @ T[:3, :3].T + T[:3, 3], Y, atol=1e-9)
    s, R, _ = decompose_similarity(T)
    assert s == pytest.approx(1.07, rel=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    # the pivot moves only by the translation (radius * t): rotation and scale act about it
    np.testing.assert_allclose(
        sim.apply_points(torch.tensor(pivot)[None]).detach().numpy()[0],
        pivot + 5.0 * np.array([0.1, -0.2, 0.05]),
        atol=1e-9,
    )


def test_gaussian_frames_follow_the_transform() -> None:
    sim = Sim3(np.zeros(3), 1.0, dtype=torch.float64)
    with torch.no_grad():
        sim.log_s.fill_(np.log(2.0))
        sim.q.copy_(torch.tensor(np.roll(Rotation.from_euler("z", 30, degrees=True).as_quat(), 1)))
    q = torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64)
    np.testing.assert_allclose(
        quat_to_rotmat(sim.apply_quats(q))[0].detach().numpy(), sim.rotation().detach().numpy(), atol=1e-12
    )
    assert sim.apply_scales(torch.ones(1, 3, dtype=torch.float64)).detach().numpy() == pytest.approx(2.0)


def test_identity_start_and_renormalisation() -> None:
    sim = Sim3(np.array([1.0, 2.0, 3.0]), 2.0)
    np.testing.assert_allclose(sim.matrix(), np.eye(4), atol=1e-7)
    with torch.no_grad():
        sim.q.mul_(3.0)
    sim.renormalize_()
    assert float(sim.q.detach().norm()) == pytest.approx(1.0, abs=1e-6)
    prev = sim.params()
    with torch.no_grad():
        sim.t.add_(torch.tensor([0.01, 0.0, 0.0]))
    assert sim.motion(prev) == pytest.approx(0.01, rel=1e-4)  # t is in radii already


def test_similarity_matrix_roundtrip() -> None:
    R = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    s, R2, t = decompose_similarity(similarity_matrix(3.5, R, [1, 2, 3]))
    assert s == pytest.approx(3.5)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t, [1, 2, 3])


def test_invalid_radius() -> None:
    with pytest.raises(ValueError):
        Sim3(np.zeros(3), 0.0)
