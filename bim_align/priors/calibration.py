"""Per-view affine calibration of relative inverse depth to the SfM points (paper section 2.4).

A monocular prediction p is inverse depth up to scale and shift; the visible SfM points give
targets t = 1/z. We fit t = a p + b robustly: seeded two-point RANSAC with an inlier threshold
relative to the median target, then least squares on the inliers and a few Huber IRLS rounds.
Views with too few points, a non-positive scale, too few inliers or a large residual are
flagged so the stage can drop them from depth supervision.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict

from bim_align.cameras import Camera


class AffineFit(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scale: float
    shift: float
    n_points: int
    n_inliers: int
    residual: float
    """Median absolute residual over all points, relative to the median target."""


class ViewCalibration(BaseModel):
    """One view's entry of ``priors/calibration.json``."""

    model_config = ConfigDict(extra="forbid")
    image: str
    ok: bool
    reason: str = ""
    scale: float = 0.0
    shift: float = 0.0
    n_points: int = 0
    n_inliers: int = 0
    residual: float = float("nan")


def _lstsq(p: np.ndarray, t: np.ndarray, w: np.ndarray | None = None) -> tuple[float, float]:
    A = np.stack([p, np.ones_like(p)], 1)
    if w is not None:
        sw = np.sqrt(w)
        A, t = A * sw[:, None], t * sw
    (a, b), *_ = np.linalg.lstsq(A, t, rcond=None)
    return float(a), float(b)


def fit_affine_robust(
    pred: np.ndarray,
    target: np.ndarray,
    *,
    inlier_threshold: float = 0.05,
    iterations: int = 200,
    seed: int = 0,
    irls_rounds: int = 5,
) -> AffineFit:
    """Robust fit of ``target = scale * pred + shift``; ``inlier_threshold`` is relative to median(target)."""
    p = np.asarray(pred, np.float64).ravel()
    t = np.asarray(target, np.float64).ravel()
    ok = np.isfinite(p) & np.isfinite(t)
    p, t = p[ok], t[ok]
    n = len(p)
    if n < 2:
        return AffineFit(scale=0.0, shift=0.0, n_points=n, n_inliers=0, residual=float("inf"))
    thr = inlier_threshold * float(np.median(np.abs(t)))
    rng = np.random.default_rng(seed)
    best = np.ones(n, bool)
    best_count = -1
    for _ in range(iterations):
        i, j = rng.choice(n, 2, replace=False)
        if p[i] == p[j]:
            continue
        a = (t[i] - t[j]) / (p[i] - p[j])
        b = t[i] - a * p[i]
        inl = np.abs(a * p + b - t) < thr
        c = int(inl.sum())
        if c > best_count:
            best, best_count = inl, c
    a, b = _lstsq(p[best], t[best]) if best.sum() >= 2 else _lstsq(p, t)
    # Huber IRLS on the inliers: noise-robust without the RANSAC threshold's hard edge
    for _ in range(irls_rounds):
        r = np.abs(a * p[best] + b - t[best])
        delta = max(1.4826 * float(np.median(r)), 1e-12 * max(thr, 1e-12))
        w = np.where(r <= delta, 1.0, delta / np.maximum(r, 1e-300))
        a, b = _lstsq(p[best], t[best], w)
    r_all = np.abs(a * p + b - t)
    inliers = int((r_all < thr).sum())
    scale_t = max(float(np.median(np.abs(t))), 1e-300)
    return AffineFit(
        scale=a, shift=b, n_points=n, n_inliers=inliers, residual=float(np.median(r_all) / scale_t)
    )


def sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Values of ``img`` at pixel positions ``uv`` (pixel centres at +0.5); NaN outside."""
    H, W = img.shape
    x = uv[:, 0] - 0.5
    y = uv[:, 1] - 0.5
    out = np.full(len(uv), np.nan)
    ok = (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    x, y = x[ok], y[ok]
    x0 = np.minimum(np.floor(x).astype(int), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(y).astype(int), H - 2 if H > 1 else 0)
    fx, fy = x - x0, y - y0
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    v = (
        img[y0, x0] * (1 - fx) * (1 - fy)
        + img[y0, x1] * fx * (1 - fy)
        + img[y1, x0] * (1 - fx) * fy
        + img[y1, x1] * fx * fy
    )
    out[ok] = v
    return out


def calibrate_view(
    pred_inv: np.ndarray,
    cam: Camera,
    points: np.ndarray,
    *,
    min_points: int = 30,
    max_residual: float = 0.1,
    inlier_threshold: float = 0.05,
    iterations: int = 200,
    min_inlier_fraction: float = 0.5,
    seed: int = 0,
    valid: np.ndarray | None = None,
    pixels: np.ndarray | None = None,
) -> ViewCalibration:
    """Fit the view's prediction to its visible SfM ``points`` (world/SfM frame) and judge the fit.

    ``pixels`` are where the points were observed in the photo (SfM keypoints: right under lens
    distortion); without them the points are projected through the pinhole ``cam.K``. ``valid``
    (bool HxW) marks prediction pixels that may be used (e.g. inverse depth > 0 for the dense
    source, where 0 is a hole).
    """
    uv, z = cam.project_photo(points)  # the depth prediction is on the photo grid
    if pixels is not None:
        uv = np.asarray(pixels, np.float64).reshape(-1, 2)
    keep = z > 0
    uv, z = uv[keep], z[keep]
    p = sample_bilinear(pred_inv.astype(np.float64), uv)
    if valid is not None:
        vs = sample_bilinear(valid.astype(np.float64), uv)
        p = np.where(vs >= 1.0 - 1e-9, p, np.nan)  # all four neighbours valid: no blending across holes
    good = np.isfinite(p)
    p, t = p[good], 1.0 / z[good]
    if len(p) < min_points:
        return ViewCalibration(
            image=cam.name,
            ok=False,
            n_points=len(p),
            reason=f"too few visible SfM points ({len(p)} < {min_points})",
        )
    fit = fit_affine_robust(p, t, inlier_threshold=inlier_threshold, iterations=iterations, seed=seed)
    base = {
        "image": cam.name,
        "scale": fit.scale,
        "shift": fit.shift,
        "n_points": fit.n_points,
        "n_inliers": fit.n_inliers,
        "residual": fit.residual,
    }
    if not fit.scale > 0:
        return ViewCalibration(ok=False, reason=f"non-positive scale {fit.scale:.4g}", **base)
    if fit.n_inliers < min_inlier_fraction * fit.n_points:
        return ViewCalibration(ok=False, reason=f"only {fit.n_inliers}/{fit.n_points} points fit", **base)
    if fit.residual > max_residual:
        return ViewCalibration(ok=False, reason=f"residual {fit.residual:.3f} > {max_residual}", **base)
    return ViewCalibration(ok=True, **base)
