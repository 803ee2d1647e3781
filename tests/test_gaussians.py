"""BIM-initialised Gaussians: samples on the surface, disks in the tangent plane, spacing-based sizes."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from bim_align.align.gaussians import gaussians_from_mesh, normals_to_quats, sample_surface
from bim_align.align.sim3_torch import Sim3, quat_to_rotmat
from bim_align.errors import InputError


def _box() -> tuple[np.ndarray, np.ndarray]:
    m = trimesh.creation.box((4.0, 2.0, 1.0))
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_normals_to_quats_rotate_z_onto_normal() -> None:
    n = np.random.default_rng(0).normal(size=(200, 3))
    n = np.vstack([n, [[0, 0, -1.0], [0, 0, 1.0]]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    R = quat_to_rotmat(torch.tensor(normals_to_quats(n))).numpy()
    np.testing.assert_allclose(R[:, :, 2], n, atol=1e-9)


def test_samples_lie_on_the_transformed_surface_with_area_density() -> None:
    V, F = _box()
    T = np.diag([100.0, 100.0, 100.0, 1.0])
    T[:3, 3] = [5, 6, 7]  # a metre box placed in a frame of centimetres
    s = sample_surface(V, F, 6000, transform=T, seed=0)
    p = (s.points - T[:3, 3]) / 100.0
    on_face = (
        np.isclose(np.abs(p[:, 0]), 2.0, atol=1e-6)
        | np.isclose(np.abs(p[:, 1]), 1.0, atol=1e-6)
        | np.isclose(np.abs(p[:, 2]), 0.5, atol=1e-6)
    )
    assert on_face.all()
    # the two 4x2 faces hold 16 of the 28 m^2: about 57% of the samples
    top_bottom = np.isclose(np.abs(p[:, 2]), 0.5, atol=1e-6).mean()
    assert top_bottom == pytest.approx(16 / 28, abs=0.03)
    # spacing is about sqrt(area / n) (in the transformed units)
    expected = 100.0 * np.sqrt(28.0 / 6000)
    assert 0.5 * expected < np.median(s.spacing) < 1.5 * expected
    # normals point out of the box along the face axis
    assert np.all(np.abs(np.abs(s.normals).max(1) - 1) < 1e-9)


def test_model_is_flat_disks_with_frozen_means_and_constant_colour() -> None:
    V, F = _box()
    m = gaussians_from_mesh(
        V, F, np.eye(4), 2000, seed=1, sigma_factor=0.5, flatness=0.1, opacity=0.9, color=0.4
    )
    assert not m.means.requires_grad and "means" not in dict(m.named_parameters())
    sc = m.log_scales.exp().detach().numpy()
    np.testing.assert_allclose(sc[:, 2], 0.1 * sc[:, 0], rtol=1e-5)
    inp = m.render_inputs(None)
    assert torch.allclose(inp["opacities"], torch.full((2000,), 0.9), atol=1e-6)
    assert torch.allclose(inp["colors"], torch.full((2000, 3), 0.4))
    # the disk normal (local z) is the face normal
    R = quat_to_rotmat(inp["quats"]).detach().numpy()
    assert np.all(np.abs(np.abs(R[:, :, 2]).max(1) - 1) < 1e-5)


def test_render_inputs_apply_the_sim3() -> None:
    V, F = _box()
    m = gaussians_from_mesh(V, F, np.eye(4), 500, seed=2, sh_degree=1)
    assert m.colors.shape == (500, 4, 3)
    sim = Sim3(m.centroid(), m.radius())
    with torch.no_grad():
        sim.log_s.fill_(np.log(1.5))
    inp = m.render_inputs(sim)
    c = torch.as_tensor(m.centroid(), dtype=torch.float32)
    assert torch.allclose(inp["means"] - c, 1.5 * (m.means - c), atol=1e-5)
    assert torch.allclose(inp["scales"], 1.5 * m.log_scales.exp(), atol=1e-6)
    assert inp["sh_degree"] == 1


def test_bad_mesh_is_an_input_error() -> None:
    with pytest.raises(InputError):
        sample_surface(np.zeros((3, 3)), np.zeros((0, 3), dtype=int), 10)
