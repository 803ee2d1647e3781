"""As-built evidence per element: support of its visible surface and the deviation of nearby points.

* Nearby points: every as-built point within the deviation radius of the aligned BIM belongs to
  the element of its closest face; its signed distance is measured along that face's normal.
* Support: a visible sample is supported when a point of its own element lies within the tolerance.
* Offset: the element's systematic displacement is the translation ``t`` that best explains the
  signed distances as ``n . t`` (point-to-plane least squares, trimmed at 3 MADs). The signed
  median alone cannot show a shifted column (its two opposite faces cancel); the fitted ``t`` can.
  Directions the normals do not constrain (a wall seen on one face) are left at 0.

All lengths here are in the frame the inputs are in (the SfM frame in the stage).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bim_align.progress.visibility import ElementRaycaster


@dataclass
class NearbyPoints:
    points: np.ndarray
    """[M,3] the kept as-built points."""
    element: np.ndarray
    """[M] element index of each kept as-built point."""
    signed: np.ndarray
    """[M] signed distance along the closest face's normal."""
    normals: np.ndarray
    """[M,3] that face's unit normal."""


def nearby_points(
    cloud: np.ndarray,
    caster: ElementRaycaster,
    face_element: np.ndarray,
    face_normals: np.ndarray,
    radius: float,
    bounds: tuple[np.ndarray, np.ndarray],
) -> NearbyPoints:
    """As-built points within ``radius`` of the mesh, each assigned to its closest face's element."""
    lo, hi = bounds
    inside = np.all((cloud >= lo - radius) & (cloud <= hi + radius), axis=1)
    P = cloud[inside]
    if len(P) == 0:
        return NearbyPoints(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 3)))
    q, face = caster.closest(P)
    keep = (face >= 0) & (np.linalg.norm(P - q, axis=1) <= radius)
    P, q, face = P[keep], q[keep], face[keep]
    n = face_normals[face]
    return NearbyPoints(P, np.asarray(face_element, np.int64)[face], np.einsum("ij,ij->i", P - q, n), n)


def supported(
    sample_points: np.ndarray, sample_element: np.ndarray, near: NearbyPoints, tolerance: float
) -> np.ndarray:
    """[S] True where an as-built point that belongs to the sample's element lies within ``tolerance``.

    Only points whose closest BIM face is the element's count: the slab a removed column stood on,
    or the wall behind it, lies within the tolerance of the column's samples but closer to its own
    surface. Points and elements share one KD-tree, the element index as a fourth coordinate spaced
    far beyond the tolerance, so one query finds same-element neighbours only.
    """
    from scipy.spatial import cKDTree

    if len(sample_points) == 0 or len(near.points) == 0:
        return np.zeros(len(sample_points), dtype=bool)
    lo, hi = near.points.min(0), near.points.max(0)
    gap = 10.0 * (float(np.linalg.norm(hi - lo)) + tolerance)
    tree = cKDTree(np.column_stack([near.points - lo, gap * near.element]))
    q = np.column_stack([np.asarray(sample_points) - lo, gap * np.asarray(sample_element, dtype=np.float64)])
    d, _ = tree.query(q, k=1, distance_upper_bound=tolerance)
    return np.isfinite(d) & (d <= tolerance)


def _solve(normals: np.ndarray, signed: np.ndarray, weights: np.ndarray, eigen_fraction: float) -> np.ndarray:
    """Weighted least squares ``signed ~ normals @ t``, unconstrained directions left at 0."""
    Nw = normals * weights[:, None]
    w, V = np.linalg.eigh(Nw.T @ normals)
    ok = w >= eigen_fraction * max(float(w.sum()), 1e-300)
    b = V.T @ (Nw.T @ signed)
    return V[:, ok] @ (b[ok] / w[ok])


def fit_offset(
    signed: np.ndarray, normals: np.ndarray, eigen_fraction: float, floor: float, iterations: int = 3
) -> tuple[np.ndarray, np.ndarray]:
    """(offset [3], inlier mask [M]): the translation that best explains ``signed ~ normals @ t``.

    The start is robust: the median signed distance of each normal direction (about 15 degree
    bins), weighted by its point count, so stray points of a neighbour cannot mask a face. Then
    residuals beyond 3 MADs, but never below ``floor`` (the noise a clean cloud still has), are
    dropped and the fit repeated on the rest.
    """
    signed = np.asarray(signed, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if len(signed) < 3:
        return np.zeros(3), np.ones(len(signed), dtype=bool)
    _, group, count = np.unique(
        np.round(normals * 4.0).astype(np.int64), axis=0, return_inverse=True, return_counts=True
    )
    group = group.ravel()
    n_g = np.zeros((len(count), 3))
    np.add.at(n_g, group, normals)
    n_g /= np.maximum(np.linalg.norm(n_g, axis=1, keepdims=True), 1e-300)
    med_g = np.array([np.median(signed[group == g]) for g in range(len(count))])
    t = _solve(n_g, med_g, count.astype(np.float64), eigen_fraction)
    keep = np.ones(len(signed), dtype=bool)
    for _ in range(iterations):
        e = signed - normals @ t
        mad = 1.4826 * np.median(np.abs(e[keep]))
        new = np.abs(e) <= max(3.0 * mad, floor)
        if new.sum() < 3:
            break
        keep = new
        t = _solve(normals[keep], signed[keep], np.ones(int(keep.sum())), eigen_fraction)
    return t, keep


@dataclass
class OffsetFit:
    """An element's fitted offset with its statistical uncertainty (frame of the inputs)."""

    vector: np.ndarray
    """[3] the fitted translation; unobservable directions are 0."""
    cov: np.ndarray
    """[3,3] its covariance from the inliers' residual spread and count (observable subspace only)."""
    basis: np.ndarray
    """[3,r] orthonormal observable directions (r = rank, 0-3)."""
    n_inliers: int
    sigma: float
    """Residual spread of the inliers (RMS about the fit)."""

    @property
    def rank(self) -> int:
        return int(self.basis.shape[1])


def offset_fit(
    signed: np.ndarray, normals: np.ndarray, eigen_fraction: float, floor: float, iterations: int = 3
) -> OffsetFit:
    """``fit_offset`` plus the offset's covariance ``sigma^2 (N^T N)^-1`` on the observable directions.

    The points are treated as independent: points of one dense depth map are not, so this
    standard error is a lower bound; ``deviation_significance`` in the stage adds the survey's
    systematic floor on top (measured on its other elements).
    """
    t, keep = fit_offset(signed, normals, eigen_fraction, floor, iterations)
    N = np.asarray(normals, dtype=np.float64)[keep]
    e = np.asarray(signed, dtype=np.float64)[keep] - N @ t
    w, V = np.linalg.eigh(N.T @ N)
    ok = w >= eigen_fraction * max(float(w.sum()), 1e-300)
    basis = V[:, ok]
    dof = max(len(e) - int(ok.sum()), 1)
    sigma = float(np.sqrt(np.sum(e**2) / dof)) if len(e) else 0.0
    cov = (basis / w[ok]) @ basis.T * sigma**2
    return OffsetFit(t, cov, basis, int(keep.sum()), sigma)


def systematic_floor(fits: list[OffsetFit]) -> float:
    """Per-axis spread of the offsets that their own standard errors do not explain (same unit).

    The median over elements of ``sqrt(max(0, |t|^2 - tr C) / rank)``: most elements stand where the
    BIM puts them, so what is left after the statistical part is the survey's systematic error
    (alignment residual, dense-cloud bias) plus the as-built scatter every element has.
    """
    vals = [
        np.sqrt(max(0.0, float(f.vector @ f.vector) - float(np.trace(f.cov))) / f.rank)
        for f in fits
        if f.rank
    ]
    return float(np.median(vals)) if vals else 0.0


def offset_significance(fit: OffsetFit, floor: float) -> float:
    """Chance of an offset at least this large from noise alone (chi-square on the observable rank).

    The noise is the fit's covariance plus ``floor``^2 per observable direction (``systematic_floor``).
    """
    from scipy.stats import chi2

    if fit.rank == 0:
        return 1.0
    B = fit.basis
    C = B.T @ fit.cov @ B + floor**2 * np.eye(fit.rank)
    x = B.T @ fit.vector
    if np.all(np.diag(C) > 0):
        d2 = float(x @ np.linalg.solve(C, x))
    else:  # no noise at all: any offset is significant
        d2 = float("inf") if np.any(x != 0) else 0.0
    return float(chi2.sf(d2, fit.rank))


def robust_stats(signed: np.ndarray) -> tuple[float, float]:
    """(median signed distance, 95th percentile of the absolute distance)."""
    if len(signed) == 0:
        return float("nan"), float("nan")
    return float(np.median(signed)), float(np.percentile(np.abs(signed), 95))
