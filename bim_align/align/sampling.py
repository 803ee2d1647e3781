"""Area-weighted uniform sampling of points on a triangle mesh (seeded).

Each point picks a triangle with probability proportional to its area, then a uniform point in it
(the square-root trick on barycentric coordinates). Used for the BIM point set of the initial
alignment, ICP and the Gaussian means of the 3DGS stages.
"""

from __future__ import annotations

import numpy as np

from bim_align.errors import InputError


def face_areas_normals(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-face areas [F] and unit normals [F,3] (zero for degenerate faces)."""
    v = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    norm = np.linalg.norm(n, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        unit = np.where(norm[:, None] > 0, n / norm[:, None], 0.0)
    return 0.5 * norm, unit


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, n_points: int, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n_points`` uniform surface samples: (points [P,3], face index [P], unit normals [P,3])."""
    if n_points <= 0:
        raise InputError(f"sample_surface: n_points must be positive (got {n_points})")
    areas, normals = face_areas_normals(vertices, faces)
    total = float(areas.sum())
    if not np.isfinite(total) or total <= 0:
        raise InputError("sample_surface: the mesh has no surface area (all faces degenerate)")
    rng = np.random.default_rng(seed)
    # Inverse-CDF sampling over the cumulative areas: exact area weighting, O(P log F).
    cdf = np.cumsum(areas)
    face = np.searchsorted(cdf, rng.random(n_points) * cdf[-1], side="right")
    face = np.minimum(face, len(areas) - 1)
    r1 = np.sqrt(rng.random(n_points))
    r2 = rng.random(n_points)
    v = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)[face]]
    pts = (1 - r1)[:, None] * v[:, 0] + (r1 * (1 - r2))[:, None] * v[:, 1] + (r1 * r2)[:, None] * v[:, 2]
    return pts, face.astype(np.int64), normals[face]
