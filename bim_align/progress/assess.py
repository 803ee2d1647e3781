"""Per-element status of the BIM under the final alignment: pure, on arrays (no files).

Frames: the BIM mesh is given in its own frame and units and moved into the SfM frame by
``bim_to_sfm`` (x' = s R x + t), where the cameras and the as-built cloud live. Tolerances are
converted cm -> BIM units (alpha) -> SfM units (s); results come back in cm, or in BIM units when
alpha is unknown (the ``*_rel`` tolerances are used then).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bim_align.align import sim3
from bim_align.align.sampling import face_areas_normals
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.geometry import median_spacing
from bim_align.progress.bleed import bleed_band
from bim_align.progress.config import ProgressConfig
from bim_align.progress.elements import ElementInfo
from bim_align.progress.evidence import (
    NearbyPoints,
    OffsetFit,
    nearby_points,
    offset_fit,
    offset_significance,
    robust_stats,
    supported,
    systematic_floor,
)
from bim_align.progress.indistinct import distinct_samples
from bim_align.progress.status import Deviation, ElementProgress, is_thin, judge
from bim_align.progress.visibility import (
    DepthLookup,
    ElementRaycaster,
    SurfaceSamples,
    observe,
    sample_elements,
)


@dataclass
class Tolerances:
    """The stage's tolerances in SfM units, and how SfM lengths convert to the reported unit."""

    support: float
    radius: float
    deviation: float
    report_per_sfm: float
    """Reported unit (cm, or BIM units without alpha) per SfM unit."""
    report_unit: str
    cloud_spacing: float
    deviation_floor: float = 0.0
    """The survey's systematic offset floor per axis (``systematic_floor`` over the fitted elements)."""

    def as_dict(self) -> dict[str, float | str]:
        r = self.report_per_sfm
        return {
            "unit": self.report_unit,
            "support": round(self.support * r, 4),
            "radius": round(self.radius * r, 4),
            "deviation": round(self.deviation * r, 4),
            "deviation_floor": round(self.deviation_floor * r, 4),
            "cloud_spacing": round(self.cloud_spacing * r, 4),
        }


@dataclass
class Assessment:
    elements: list[ElementProgress]
    tolerances: Tolerances
    info: dict = field(default_factory=dict)


def tolerances(
    cfg: ProgressConfig,
    scale: float,
    alpha_cm_per_unit: float | None,
    bim_diagonal: float,
    cloud_spacing: float,
) -> Tolerances:
    """Config tolerances in SfM units (``scale``: SfM units per BIM unit)."""
    if alpha_cm_per_unit:
        per_cm = scale / alpha_cm_per_unit
        support, radius, dev = (
            cfg.support_tolerance_cm * per_cm,
            cfg.deviation_radius_cm * per_cm,
            cfg.deviation_tolerance_cm * per_cm,
        )
        report, unit = 1.0 / per_cm, "cm"
    else:
        d = bim_diagonal * scale
        support, radius, dev = (
            cfg.support_tolerance_rel * d,
            cfg.deviation_radius_rel * d,
            cfg.deviation_tolerance_rel * d,
        )
        report, unit = 1.0 / scale, "bim_units"
    support = max(support, cfg.support_spacing_factor * cloud_spacing)
    return Tolerances(support, max(radius, support), dev, report, unit, cloud_spacing)


def _element_offsets(
    near: NearbyPoints, order: np.ndarray, bounds: np.ndarray, cfg: ProgressConfig, deviation: float
) -> dict[int, OffsetFit]:
    """Element index -> its fitted 3D offset (SfM frame), for the elements with enough nearby points.

    ``order``/``bounds``: the nearby points sorted by element and each element's slice of them.
    """
    offsets: dict[int, OffsetFit] = {}
    for k in range(len(bounds) - 1):
        sel = order[bounds[k] : bounds[k + 1]]
        if len(sel) >= cfg.min_deviation_points:
            offsets[k] = offset_fit(
                near.signed[sel], near.normals[sel], cfg.observable_eigen_fraction, floor=0.25 * deviation
            )
    return offsets


def _observe_and_support(
    V: np.ndarray,
    faces: np.ndarray,
    fe: np.ndarray,
    n_el: int,
    cameras: Sequence[Camera],
    cloud_sfm: np.ndarray,
    cfg: ProgressConfig,
    depth: DepthLookup | None,
    tol: Tolerances,
):
    """(samples, visible, supported, free space, nearby points, observations) of the aligned BIM ``V``
    (SfM frame)."""
    samples = sample_elements(V, faces, fe, n_el, cfg.n_samples, cfg.min_samples_per_element, cfg.seed)
    caster = ElementRaycaster(V, faces)
    use_depth = depth is not None and cfg.use_depth_maps
    obs = observe(
        samples,
        cameras,
        caster,
        fe,
        cfg.max_incidence_deg,
        cfg.hit_tolerance_rel,
        depth if use_depth else None,
        tol.support,
        cfg.silhouette_probe_spacings * tol.cloud_spacing,
    )
    visible = obs.views >= cfg.min_views
    _, face_normals = face_areas_normals(V, faces)
    near = nearby_points(cloud_sfm, caster, fe, face_normals, tol.radius, (V.min(0), V.max(0)))
    sup = np.zeros(len(visible), dtype=bool)
    sup[visible] = supported(samples.points[visible], samples.element[visible], near, tol.support)
    free = visible & ~sup & (obs.beyond >= cfg.min_free_space_views) & (obs.beyond > obs.agree)
    return samples, visible, sup, free, near, obs


def _judged_counts(
    samples: SurfaceSamples,
    visible: np.ndarray,
    sup: np.ndarray,
    free: np.ndarray,
    use_depth: bool,
    n_el: int,
    cfg: ProgressConfig,
    tol: Tolerances,
    thin: np.ndarray,
) -> tuple[np.ndarray | None, np.ndarray, np.ndarray, np.ndarray]:
    """(share of each element's visible samples in the bleed band or None when the rule is off, and the
    [n_el] visible, supported and seen-through sample counts its status is judged on).

    Those are the counts over the samples outside the band (``bleed``) where the element is well observed
    there and seen through (``bleed_*`` fields), else over all its visible samples. ``thin`` [n_el]
    elements are always judged on all of theirs: stereo sees past them whether they stand or not, so
    the silhouette rule (``status.judge``) decides them.
    """

    def count(m: np.ndarray) -> np.ndarray:
        return np.bincount(samples.element, weights=m, minlength=n_el)

    n_v, n_sup, n_free = count(visible), count(sup), count(free)
    if cfg.bleed_band_spacings <= 0:
        return None, n_v, n_sup, n_free
    band = np.zeros(len(visible), dtype=bool)
    band[visible] = bleed_band(
        samples.points[visible],
        samples.element[visible],
        sup[visible],
        cfg.bleed_band_spacings * tol.cloud_spacing,
    )
    observed = (sup | free) if use_depth else visible
    c_v, c_sup, c_free, c_obs = (count(m & ~band) for m in (visible, sup, free, observed))
    clear = (
        (c_obs >= cfg.min_visible_samples)
        & (c_obs >= cfg.bleed_min_clear_fraction * count(observed))
        & (c_free >= cfg.bleed_clear_free_fraction * c_v)
        & ~thin
    )
    band_frac = np.divide(count(band), n_v, out=np.zeros(n_el), where=n_v > 0)
    return band_frac, *(np.where(clear, c, a) for c, a in ((c_v, n_v), (c_sup, n_sup), (c_free, n_free)))


def _distinct_counts(
    V: np.ndarray,
    faces: np.ndarray,
    fe: np.ndarray,
    n_el: int,
    samples,
    visible: np.ndarray,
    cfg: ProgressConfig,
    tol: Tolerances,
) -> np.ndarray | None:
    """[n_el] visible samples per element with no other element within the tolerance (None: rule off)."""
    if cfg.indistinct_distance_factor <= 0:
        return None
    ok = distinct_samples(
        samples.points[visible],
        samples.element[visible],
        V,
        faces,
        fe,
        n_el,
        cfg.indistinct_distance_factor * tol.support,
        cfg.indistinct_max_surface_samples,
        cfg.seed + 1,
    )
    return np.bincount(samples.element[visible][ok], minlength=n_el)


def _deviation(
    signed: np.ndarray, fit: OffsetFit | None, floor: float, r: float, R: np.ndarray
) -> tuple[Deviation, float | None, float | None]:
    """(reported Deviation, offset length and its p-value in SfM units) of one element's nearby points."""
    dev = Deviation()
    if len(signed):
        med, p95 = robust_stats(signed)
        dev.median, dev.p95 = round(med * r, 3), round(p95 * r, 3)
    if fit is None:
        return dev, None, None
    offset = float(np.linalg.norm(fit.vector))
    offset_p = offset_significance(fit, floor)
    dev.offset = round(offset * r, 3)
    dev.offset_vector = [round(float(x) * r, 3) for x in R.T @ fit.vector]  # back into BIM axes
    u = fit.vector / offset if offset > 0 else np.zeros(3)
    dev.offset_se = round(float(np.sqrt(max(u @ fit.cov @ u, 0.0))) * r, 4)
    dev.offset_p = float(f"{offset_p:.3g}")
    return dev, offset, offset_p


def _run_info(
    samples: SurfaceSamples,
    visible: np.ndarray,
    free: np.ndarray,
    use_depth: bool,
    n_cameras: int,
    n_cloud: int,
    near: NearbyPoints,
) -> dict:
    """The assessment's counts (``Assessment.info``)."""
    n_vis, n_free = int(visible.sum()), int(free.sum())
    info = {"n_samples": len(samples.points), "n_visible_samples": n_vis, "n_free_space_samples": n_free}
    info |= {"depth_maps": use_depth, "n_cameras": n_cameras, "n_cloud_points": n_cloud}
    return info | {"n_nearby_points": len(near.signed)}


def assess_elements(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_element: np.ndarray,
    infos: Sequence[ElementInfo],
    bim_to_sfm: np.ndarray,
    cameras: Sequence[Camera],
    cloud_sfm: np.ndarray,
    alpha_cm_per_unit: float | None,
    cfg: ProgressConfig,
    depth: DepthLookup | None = None,
    cloud_spacing: float | None = None,
) -> Assessment:
    """Visibility, support, deviation and status of every element.

    Args:
        vertices: [V,3] BIM vertices in BIM units; faces [F,3]; face_element [F] index into ``infos``.
        bim_to_sfm: 4x4 similarity of the final alignment.
        cameras: registered cameras (SfM frame).
        cloud_sfm: [N,3] as-built points (SfM frame).
        depth: image name -> z-depth map [H,W] in SfM units (the dense stage's), for the free-space test.
        cloud_spacing: median nearest-neighbour spacing of ``cloud_sfm`` when the caller has it.
    """
    if len(faces) == 0:
        raise InputError("the BIM mesh has no faces: check bim/mesh.npz (re-run the BIM stage)")
    if len(cloud_sfm) == 0:
        raise InputError("the as-built cloud is empty: re-run the dense stage (dense/dense.ply)")
    T = np.asarray(bim_to_sfm, dtype=np.float64)
    s, R, _ = sim3.decompose_sim3(T)
    V = sim3.apply(T, vertices)
    fe = np.asarray(face_element, dtype=np.int64)
    n_el = len(infos)
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    spacing = median_spacing(cloud_sfm) if cloud_spacing is None else cloud_spacing
    tol = tolerances(cfg, s, alpha_cm_per_unit, diag, spacing)
    samples, visible, sup, free, near, obs = _observe_and_support(
        V, faces, fe, n_el, cameras, cloud_sfm, cfg, depth, tol
    )
    use_depth = depth is not None and cfg.use_depth_maps
    n_dist = _distinct_counts(V, faces, fe, n_el, samples, visible, cfg, tol)
    n_s = np.bincount(samples.element, minlength=n_el)
    n_v = np.bincount(samples.element, weights=visible, minlength=n_el)
    # Of the (visible sample, view) observations, those next to a silhouette: a thin element's.
    n_obs = np.bincount(samples.element[visible], weights=obs.views[visible], minlength=n_el)
    n_edge = np.bincount(samples.element[visible], weights=obs.edge[visible], minlength=n_el)
    probing = cfg.silhouette_probe_spacings > 0
    edge_fracs = [float(n_edge[k] / n_obs[k]) if probing and n_obs[k] else None for k in range(n_el)]
    thin = np.array([is_thin(f, cfg) for f in edge_fracs], dtype=bool)
    band_frac, n_v_j, n_sup_j, n_free_j = _judged_counts(
        samples, visible, sup, free, use_depth, n_el, cfg, tol, thin
    )
    order = np.argsort(near.element, kind="stable")
    bounds = np.searchsorted(near.element[order], np.arange(n_el + 1))
    r = tol.report_per_sfm
    offsets = _element_offsets(near, order, bounds, cfg, tol.deviation)
    tol.deviation_floor = systematic_floor(list(offsets.values()))
    out: list[ElementProgress] = []
    for k, info in enumerate(infos):
        sel = order[bounds[k] : bounds[k + 1]]
        vis_frac = float(n_v[k] / n_s[k]) if n_s[k] else 0.0
        sup_frac = float(n_sup_j[k] / n_v_j[k]) if n_v_j[k] else 0.0
        free_frac = (float(n_free_j[k] / n_v_j[k]) if n_v_j[k] else 0.0) if use_depth else None
        dev, offset, offset_p = _deviation(near.signed[sel], offsets.get(k), tol.deviation_floor, r, R)
        n_d = None if n_dist is None else int(n_dist[k])
        edge_frac = edge_fracs[k]
        status, reason = judge(
            vis_frac,
            int(n_v[k]),
            sup_frac,
            free_frac,
            offset,
            len(sel),
            tol.deviation,
            cfg,
            offset_p,
            n_d,
            edge_frac,
        )
        out.append(
            ElementProgress(
                id=info.id,
                name=info.name,
                ifc_class=info.ifc_class,
                storey=info.storey,
                status=status,
                visible_fraction=round(vis_frac, 4),
                supported_fraction=round(sup_frac, 4),
                free_space_fraction=None if free_frac is None else round(free_frac, 4),
                distinct_fraction=None if n_d is None else round(n_d / n_v[k], 4) if n_v[k] else 0.0,
                silhouette_fraction=None if edge_frac is None else round(edge_frac, 4),
                bleed_band_fraction=None if band_frac is None else round(float(band_frac[k]), 4),
                reason=reason,
                deviation_cm=dev,
                n_points=len(sel),
                n_samples=int(n_s[k]),
            )
        )
    return Assessment(
        out, tol, _run_info(samples, visible, free, use_depth, len(cameras), len(cloud_sfm), near)
    )
