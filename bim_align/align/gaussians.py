"""BIM-initialised Gaussians: frozen means on the BIM surface, learnable appearance (paper 2.4).

The means are P points sampled area-weighted on the BIM mesh after the previous stage's transform
(so they live in the SfM frame); they never move except through the global Sim(3). Each Gaussian
starts as a flat disk in the surface's tangent plane (the BIM is a surface, not a volume), with a
radius set from its neighbours' spacing and a constant colour. There is no densification or
pruning: the Gaussian set is the BIM's geometry, which is what makes the Sim(3) identifiable.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from bim_align.align.sim3_torch import Sim3
from bim_align.errors import InputError
from bim_align.geometry import transform_points

SH_C0 = 0.28209479177387814
"""Zeroth spherical-harmonic basis constant: rgb = 0.5 + SH_C0 * dc (3DGS convention)."""


@dataclass
class SurfaceSamples:
    """Points on a mesh with their unit normals and local spacing (all in the same frame)."""

    points: np.ndarray
    normals: np.ndarray
    spacing: np.ndarray
    face_index: np.ndarray


def sample_surface(
    vertices: np.ndarray,
    faces: np.ndarray,
    n_points: int,
    transform: np.ndarray | None = None,
    seed: int = 0,
    k_neighbours: int = 4,
) -> SurfaceSamples:
    """Area-weighted samples of the (transformed) mesh, with face normals and neighbour spacing.

    A similarity preserves area ratios, so sampling the transformed mesh is sampling the BIM and
    transforming the samples. ``spacing`` is the mean distance to the ``k_neighbours`` nearest
    samples, clipped to [0.5, 2] x its median so isolated samples do not become huge disks.
    """
    import trimesh

    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    if V.ndim != 2 or V.shape[1] != 3 or F.ndim != 2 or F.shape[1] != 3 or len(F) == 0:
        raise InputError(
            "the BIM mesh must have vertices [N,3] and triangle faces [M,3]; re-export the BIM as a "
            "triangle mesh"
        )
    if transform is not None:
        V = transform_points(transform, V)
    mesh = trimesh.Trimesh(V, F, process=False)
    area = mesh.area_faces
    if not np.isfinite(area).all() or area.sum() <= 0:
        raise InputError("the BIM mesh has no surface area (degenerate triangles); check the BIM file")
    pts, fidx = trimesh.sample.sample_surface(mesh, int(n_points), seed=int(seed))
    normals = np.asarray(mesh.face_normals)[fidx]
    tree = cKDTree(pts)
    k = min(k_neighbours + 1, len(pts))
    d, _ = tree.query(pts, k=k)
    spacing = d[:, 1:].mean(axis=1) if k > 1 else np.full(len(pts), np.sqrt(area.sum() / len(pts)))
    med = (
        float(np.median(spacing[spacing > 0]))
        if np.any(spacing > 0)
        else float(np.sqrt(area.sum() / len(pts)))
    )
    spacing = np.clip(spacing, 0.5 * med, 2.0 * med)
    return SurfaceSamples(np.asarray(pts), np.asarray(normals), spacing, np.asarray(fidx))


def normals_to_quats(normals: np.ndarray) -> np.ndarray:
    """Quaternions wxyz rotating the local z axis onto each unit normal (disk lies in the tangent plane)."""
    n = np.asarray(normals, dtype=np.float64)
    n = n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-12)
    # q = (1 + z.n, z x n) normalised: the half-way rotation; z x n = (-n_y, n_x, 0)
    w = 1.0 + n[:, 2]
    q = np.stack([w, -n[:, 1], n[:, 0], np.zeros(len(n))], axis=1)
    flip = w < 1e-8  # n = -z: any half-turn about an axis in the plane
    q[flip] = [0.0, 1.0, 0.0, 0.0]
    return q / np.linalg.norm(q, axis=1, keepdims=True)


class GaussianModel(nn.Module):
    """Gaussians with frozen means; appearance (and optionally shape) learnable."""

    def __init__(
        self,
        samples: SurfaceSamples,
        sh_degree: int = 0,
        sigma_factor: float = 0.5,
        flatness: float = 0.1,
        opacity: float = 0.95,
        color: float = 0.5,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        n = len(samples.points)
        if n == 0:
            raise InputError("no Gaussians: the BIM mesh produced no surface samples")
        self.sh_degree = int(sh_degree)
        self.register_buffer("means", torch.as_tensor(samples.points, dtype=dtype))
        self.quats = nn.Parameter(torch.as_tensor(normals_to_quats(samples.normals), dtype=dtype))
        sig = sigma_factor * np.asarray(samples.spacing, dtype=np.float64)
        log_scales = np.log(np.stack([sig, sig, flatness * sig], axis=1))
        self.log_scales = nn.Parameter(torch.as_tensor(log_scales, dtype=dtype))
        op = float(np.clip(opacity, 1e-4, 1 - 1e-4))
        self.opacity_logits = nn.Parameter(torch.full((n,), float(np.log(op / (1 - op))), dtype=dtype))
        # colours: plain RGB for degree 0 (the renderer takes [N,3]); SH coefficients otherwise
        if self.sh_degree == 0:
            self.colors = nn.Parameter(torch.full((n, 3), float(color), dtype=dtype))
        else:
            k = (self.sh_degree + 1) ** 2
            sh = torch.zeros((n, k, 3), dtype=dtype)
            sh[:, 0, :] = (float(color) - 0.5) / SH_C0
            self.colors = nn.Parameter(sh)

    def __len__(self) -> int:
        return int(self.means.shape[0])

    def geometry_parameters(self) -> list[nn.Parameter]:
        return [self.quats, self.log_scales, self.opacity_logits]

    def appearance_parameters(self) -> list[nn.Parameter]:
        return [self.colors]

    def centroid(self) -> np.ndarray:
        return self.means.double().mean(0).cpu().numpy()

    def radius(self) -> float:
        """RMS distance of the means to their centroid: the scene scale of this model."""
        c = self.means.double().mean(0)
        return float(((self.means.double() - c) ** 2).sum(1).mean().sqrt())

    def render_inputs(self, sim3: Sim3 | None = None) -> dict[str, torch.Tensor | int | None]:
        """Tensors for ``bim_align.render.render``: the Gaussians after the Sim(3)."""
        means = self.means
        quats = self.quats / self.quats.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        scales = self.log_scales.exp()
        if sim3 is not None:
            means = sim3.apply_points(means)
            quats = sim3.apply_quats(quats)
            scales = sim3.apply_scales(scales)
        opac = torch.sigmoid(self.opacity_logits)
        colors = self.colors.clamp(0.0, 1.0) if self.sh_degree == 0 else self.colors
        return {
            "means": means,
            "quats": quats,
            "scales": scales,
            "opacities": opac,
            "colors": colors,
            "sh_degree": None if self.sh_degree == 0 else self.sh_degree,
        }


def gaussians_from_mesh(
    vertices: np.ndarray,
    faces: np.ndarray,
    transform: np.ndarray,
    n_points: int,
    seed: int = 0,
    sh_degree: int = 0,
    sigma_factor: float = 0.5,
    flatness: float = 0.1,
    opacity: float = 0.95,
    color: float = 0.5,
) -> GaussianModel:
    """The Gaussian model of the BIM mesh placed by ``transform`` (4x4 BIM -> SfM)."""
    samples = sample_surface(vertices, faces, n_points, transform=transform, seed=seed)
    return GaussianModel(
        samples,
        sh_degree=sh_degree,
        sigma_factor=sigma_factor,
        flatness=flatness,
        opacity=opacity,
        color=color,
    )
