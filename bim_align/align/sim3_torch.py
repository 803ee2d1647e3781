"""A learnable Sim(3) in PyTorch: (log s, unit quaternion wxyz, t), pivoted about a centre.

The transform acts on the Gaussians (means, rotations, scales), never on the cameras:

    x' = s R (x - c) + c + r * t_hat

with ``c`` the pivot (the centroid of the BIM samples in the frame the stage starts from) and ``r``
the scene radius. Pivoting about the centroid decouples the parameters: about the SfM origin, which
may lie far from the building, a small rotation or scale change also moves the building by
(angle or ds) * |c|, so rotation, scale and translation gradients are strongly correlated and the
problem is badly conditioned (Adam's per-parameter steps then trade one for another). About ``c``
the three act on orthogonal-ish image motions. Measuring ``t`` in units of ``r`` makes every
parameter dimensionless, so one learning rate schedule suits any SfM scale. ``matrix()`` still
reports the full 4x4 similarity in the ordinary x' = s R x + b form.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from bim_align.align.sim3 import sim3_matrix


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternions wxyz [..., 4] -> rotation matrices [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b of quaternions wxyz (broadcasting); R(a*b) = R(a) R(b)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix 3x3 -> unit quaternion wxyz (numpy, w >= 0)."""
    R = np.asarray(R, dtype=np.float64)
    tr = np.trace(R)
    if tr > 0:
        S = math.sqrt(tr + 1.0) * 2
        q = [0.25 * S, (R[2, 1] - R[1, 2]) / S, (R[0, 2] - R[2, 0]) / S, (R[1, 0] - R[0, 1]) / S]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        S = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = [(R[2, 1] - R[1, 2]) / S, 0.25 * S, (R[0, 1] + R[1, 0]) / S, (R[0, 2] + R[2, 0]) / S]
    elif R[1, 1] > R[2, 2]:
        S = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = [(R[0, 2] - R[2, 0]) / S, (R[0, 1] + R[1, 0]) / S, 0.25 * S, (R[1, 2] + R[2, 1]) / S]
    else:
        S = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = [(R[1, 0] - R[0, 1]) / S, (R[0, 2] + R[2, 0]) / S, (R[1, 2] + R[2, 1]) / S, 0.25 * S]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def decompose_similarity(T: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """4x4 similarity x' = s R x + t -> (s, R, t)."""
    T = np.asarray(T, dtype=np.float64)
    A = T[:3, :3]
    s = float(np.cbrt(np.linalg.det(A)))
    return s, A / s, T[:3, 3].copy()


similarity_matrix = sim3_matrix
"""4x4 matrix of ``x' = s R x + t`` (the numpy ``sim3.sim3_matrix``, kept under this name here)."""


class Sim3(nn.Module):
    """Learnable similarity about a pivot; starts at the identity."""

    def __init__(self, pivot: np.ndarray | torch.Tensor, radius: float, dtype: torch.dtype = torch.float32):
        super().__init__()
        if not (radius > 0 and math.isfinite(radius)):
            raise ValueError(f"Sim3 radius must be positive and finite, got {radius}")
        self.register_buffer(
            "pivot", torch.as_tensor(np.asarray(pivot, dtype=np.float64), dtype=dtype).reshape(3)
        )
        self.radius = float(radius)
        self.log_s = nn.Parameter(torch.zeros(1, dtype=dtype))
        self.q = nn.Parameter(torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype))
        self.t = nn.Parameter(torch.zeros(3, dtype=dtype))
        """Translation in units of ``radius``."""

    # --- the transform ---------------------------------------------------------------------------
    def scale(self) -> torch.Tensor:
        return self.log_s.exp()

    def unit_q(self) -> torch.Tensor:
        return self.q / self.q.norm().clamp_min(1e-12)

    def rotation(self) -> torch.Tensor:
        return quat_to_rotmat(self.unit_q())

    def apply_points(self, x: torch.Tensor) -> torch.Tensor:
        R = self.rotation()
        return self.scale() * ((x - self.pivot) @ R.T) + self.pivot + self.radius * self.t

    def apply_quats(self, q: torch.Tensor) -> torch.Tensor:
        """Rotate per-Gaussian orientations: R' = R_sim R_g."""
        return quat_multiply(self.unit_q().expand_as(q), q)

    def apply_scales(self, scales: torch.Tensor) -> torch.Tensor:
        return scales * self.scale()

    @torch.no_grad()
    def renormalize_(self) -> None:
        """Project the quaternion back onto the unit sphere (called after every optimiser step)."""
        self.q.div_(self.q.norm().clamp_min(1e-12))
        if self.q[0] < 0:
            self.q.neg_()

    # --- reporting --------------------------------------------------------------------------------
    @torch.no_grad()
    def matrix(self) -> np.ndarray:
        """The full 4x4 similarity x' = s R x + b (float64) this module applies."""
        s = float(self.scale().double())
        R = self.rotation().double().cpu().numpy()
        c = self.pivot.double().cpu().numpy()
        t = self.radius * self.t.double().cpu().numpy()
        return similarity_matrix(s, R, c + t - s * R @ c)

    @torch.no_grad()
    def params(self) -> dict[str, float | list[float]]:
        """Current parameters (for histories): log_s, q (wxyz), t (SfM units), angle_deg."""
        q = self.unit_q().double().cpu().numpy()
        angle = 2 * math.degrees(math.acos(min(1.0, abs(float(q[0])))))
        return {
            "log_s": float(self.log_s),
            "q": [float(v) for v in q],
            "t": [float(v) for v in (self.radius * self.t.double().cpu().numpy())],
            "angle_deg": angle,
        }

    @torch.no_grad()
    def motion(self, previous: dict[str, float | list[float]]) -> float:
        """How far the bounding sphere moved since ``previous`` (a ``params()``), in units of radius.

        Sum of the scale, rotation and translation displacements of a point on the sphere: the
        convergence measure of early stopping, independent of the SfM frame's scale.
        """
        now = self.params()
        ds = abs(now["log_s"] - previous["log_s"])
        qa = np.asarray(now["q"])
        qb = np.asarray(previous["q"])
        dang = 2 * math.acos(min(1.0, abs(float(qa @ qb))))
        dt = float(np.linalg.norm(np.asarray(now["t"]) - np.asarray(previous["t"]))) / self.radius
        return ds + dang + dt
