"""Registering an SfM model to metric, gravity-aligned local coordinates from GPS (issue 16 item 4).

GPS positions (WGS84 latitude, longitude, ellipsoidal-or-MSL altitude) go to ECEF and then to a
local East-North-Up frame at the first fix; a similarity from the SfM camera centres to those ENU
positions is fitted robustly (RANSAC over minimal triples, then local optimisation: refits on the
inliers until they stop changing), so a few bad fixes do not move the frame. The result is metres,
z up, x east. A GPS error is absolute (the receiver's accuracy), so the inlier threshold is in metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bim_align.errors import InputError
from bim_align.geometry import transform_points, umeyama

_WGS84_A = 6_378_137.0
_WGS84_F = 1.0 / 298.257223563
_WGS84_E2 = _WGS84_F * (2.0 - _WGS84_F)


def geodetic_to_ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    """ECEF metres [N, 3] of WGS84 latitude/longitude (degrees) and height (metres)."""
    lat, lon = np.radians(np.asarray(lat_deg, np.float64)), np.radians(np.asarray(lon_deg, np.float64))
    h = np.asarray(alt_m, np.float64)
    n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + h) * np.cos(lat) * np.cos(lon),
            (n + h) * np.cos(lat) * np.sin(lon),
            (n * (1.0 - _WGS84_E2) + h) * np.sin(lat),
        ],
        axis=-1,
    ).reshape(-1, 3)


def ecef_to_geodetic(xyz: np.ndarray) -> np.ndarray:
    """WGS84 (latitude deg, longitude deg, height m) [N, 3] of ECEF points (iterated; mm-exact near the surface)."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    x, y, z = xyz.T
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - _WGS84_E2))
    for _ in range(8):
        n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
        h = p / np.maximum(np.cos(lat), 1e-12) - n
        lat = np.arctan2(z, p * (1.0 - _WGS84_E2 * n / (n + h)))
    n = _WGS84_A / np.sqrt(1.0 - _WGS84_E2 * np.sin(lat) ** 2)
    h = p / np.maximum(np.cos(lat), 1e-12) - n
    return np.stack([np.degrees(lat), np.degrees(lon), h], axis=-1)


def _enu_rotation(lat0: float, lon0: float) -> np.ndarray:
    """Rows: east, north, up unit vectors in ECEF at (lat0, lon0)."""
    la, lo = math.radians(lat0), math.radians(lon0)
    return np.array(
        [
            [-math.sin(lo), math.cos(lo), 0.0],
            [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
            [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)],
        ]
    )


def geodetic_to_enu(lla: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """ENU metres [N, 3] of (lat, lon, alt) rows about ``origin`` = (lat0, lon0, alt0)."""
    lla = np.asarray(lla, np.float64).reshape(-1, 3)
    o = geodetic_to_ecef(*(np.array([v]) for v in origin))[0]
    return (geodetic_to_ecef(lla[:, 0], lla[:, 1], lla[:, 2]) - o) @ _enu_rotation(origin[0], origin[1]).T


def enu_to_geodetic(enu: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """(lat, lon, alt) rows of ENU metres about ``origin`` (the inverse of ``geodetic_to_enu``)."""
    enu = np.asarray(enu, np.float64).reshape(-1, 3)
    o = geodetic_to_ecef(*(np.array([v]) for v in origin))[0]
    return ecef_to_geodetic(enu @ _enu_rotation(origin[0], origin[1]) + o)


@dataclass
class RobustSim3:
    """A similarity ``dst ~ T src`` with its inliers and per-pair residuals (``dst`` units)."""

    T: np.ndarray
    inliers: np.ndarray
    residuals: np.ndarray


def _non_degenerate(P: np.ndarray, min_extent: float) -> bool:
    """Three points span a triangle whose smallest height is at least ``min_extent`` (fixes a rotation)."""
    a, b, c = P
    area2 = float(np.linalg.norm(np.cross(b - a, c - a)))
    longest = max(float(np.linalg.norm(b - a)), float(np.linalg.norm(c - a)), float(np.linalg.norm(c - b)))
    return longest > 0 and area2 / longest >= min_extent


def _fit(src: np.ndarray, dst: np.ndarray) -> np.ndarray | None:
    """Umeyama, or None when the source points are collinear (the rotation is free)."""
    try:
        return umeyama(src, dst)
    except InputError:
        return None


def robust_similarity(
    src: np.ndarray, dst: np.ndarray, inlier_m: float, *, iterations: int = 500, seed: int = 0
) -> RobustSim3 | None:
    """RANSAC + LO similarity from ``src`` [N, 3] to ``dst`` [N, 3]; None when no sample fixes a rotation.

    A minimal sample is 3 pairs whose ``dst`` triangle is not thinner than ``inlier_m`` (a thinner
    one leaves the roll about its long side to the noise). The best consensus set is refitted by
    least squares (Umeyama) until the inliers stop changing.
    """
    src = np.asarray(src, np.float64).reshape(-1, 3)
    dst = np.asarray(dst, np.float64).reshape(-1, 3)
    n = len(src)
    if n < 3:
        return None
    rng = np.random.default_rng(seed)
    best_T, best_in, best_cost = None, np.zeros(n, bool), math.inf
    for _ in range(iterations):
        idx = rng.choice(n, 3, replace=False)
        if not _non_degenerate(dst[idx], inlier_m):
            continue
        T = _fit(src[idx], dst[idx])
        if T is None:
            continue
        r = np.linalg.norm(transform_points(T, src) - dst, axis=1)
        inl = r < inlier_m
        cost = float(np.minimum(r, inlier_m).sum())  # MSAC: ties between equal counts go to the tighter fit
        if inl.sum() > best_in.sum() or (inl.sum() == best_in.sum() and cost < best_cost):
            best_T, best_in, best_cost = T, inl, cost
    if best_T is None or best_in.sum() < 3:
        return None
    T, inl = best_T, best_in
    for _ in range(10):  # local optimisation
        T_new = _fit(src[inl], dst[inl])
        if T_new is None:  # the inliers are collinear in the SfM frame: keep the sample's fit
            break
        r = np.linalg.norm(transform_points(T_new, src) - dst, axis=1)
        new = r < inlier_m
        if new.sum() < 3:
            break
        T = T_new
        if np.array_equal(new, inl):
            break
        inl = new
    r = np.linalg.norm(transform_points(T, src) - dst, axis=1)
    return RobustSim3(T, r < inlier_m, r)


@dataclass
class Georeference:
    """SfM -> local ENU similarity fitted from GPS, and how well the cameras agree with it."""

    sfm_to_enu: np.ndarray
    """4x4, x_enu = s R x_sfm + t (metres; x east, y north, z up)."""
    origin: tuple[float, float, float]
    """(latitude deg, longitude deg, altitude m) of the ENU origin: the first fix used."""
    scale: float
    """Metres per SfM unit before the registration."""
    residuals_m: dict[str, float] = field(default_factory=dict)
    """Per camera: distance between its registered centre and its GPS position."""
    inliers: list[str] = field(default_factory=list)
    n_gps: int = 0
    """Cameras that had a GPS position and a pose."""

    @property
    def n_used(self) -> int:
        return len(self.inliers)

    def to_json(self) -> dict:
        inl = [self.residuals_m[n] for n in self.inliers]
        return {
            "frame": "ENU",
            "origin": {"latitude": self.origin[0], "longitude": self.origin[1], "altitude": self.origin[2]},
            "sfm_to_enu": [[float(v) for v in row] for row in self.sfm_to_enu],
            "scale_m_per_sfm_unit": self.scale,
            "n_gps": self.n_gps,
            "n_used": self.n_used,
            "rmse_m": float(np.sqrt(np.mean(np.square(inl)))) if inl else None,
            "median_residual_m": float(np.median(inl)) if inl else None,
            "residual_m": {k: round(v, 4) for k, v in sorted(self.residuals_m.items())},
            "outliers": sorted(set(self.residuals_m) - set(self.inliers)),
        }


def georeference(
    centres: dict[str, np.ndarray],
    gps: dict[str, tuple[float, float, float]],
    *,
    inlier_m: float,
    min_cameras: int = 3,
    seed: int = 0,
) -> tuple[Georeference | None, str]:
    """Fit SfM -> ENU from camera centres and their GPS (lat, lon, alt); (None, why) when it cannot.

    It cannot with fewer than ``min_cameras`` cameras with both, when the GPS positions are too
    close together or on a line for their accuracy (``inlier_m``), or when fewer than
    ``min_cameras`` fixes agree with one similarity.
    """
    names = sorted(n for n in centres if n in gps)
    if len(names) < max(min_cameras, 3):
        return None, f"{len(names)} registered camera(s) with GPS, at least {max(min_cameras, 3)} needed"
    lla = np.array([gps[n] for n in names], np.float64)
    origin = (float(lla[0, 0]), float(lla[0, 1]), float(lla[0, 2]))
    enu = geodetic_to_enu(lla, origin)
    src = np.array([centres[n] for n in names], np.float64)
    fit = robust_similarity(src, enu, inlier_m, seed=seed)
    if fit is None:
        return None, (
            f"the GPS positions of {len(names)} cameras span no triangle wider than the GPS accuracy "
            f"({inlier_m:g} m): too close together or on one line to fix the rotation"
        )
    if fit.inliers.sum() < max(min_cameras, 3):
        return None, f"only {int(fit.inliers.sum())} of {len(names)} GPS fixes agree within {inlier_m:g} m"
    used = [n for n, k in zip(names, fit.inliers) if k]
    # ENU at the first fix actually used (the frame must not hang off an outlier), refitted there.
    o = lla[names.index(used[0])]
    origin = (float(o[0]), float(o[1]), float(o[2]))
    enu = geodetic_to_enu(lla, origin)
    T = umeyama(src[fit.inliers], enu[fit.inliers])
    resid = np.linalg.norm(transform_points(T, src) - enu, axis=1)
    scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    res = {n: float(r) for n, r in zip(names, resid)}
    return Georeference(T, origin, scale, res, used, len(names)), ""
