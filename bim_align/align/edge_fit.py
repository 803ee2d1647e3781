"""Model-based edge alignment: the BIM's visible feature edges fitted to the photos' gradients (mask-free).

Classic model-based tracking (RAPID; the moving edges of ViSP): the BIM's feature edges are sampled in
3D, projected at the current pose into every view, hidden samples dropped (the BIM's own z-buffer, and
the dense depth where something observed lies in front: scaffold, a crane, a container), and from each
sample the photo is searched along the edge's image normal, within ``radius`` pixels, for a gradient of the
same orientation (the peak nearest the projected sample among those at least ``peak_ratio`` of the
strongest). One Sim(3) update for all views at once minimises the robust
(Tukey) point-to-line distances along the normals, Gauss-Newton, re-searching every iteration over
shrinking radii. It never reads a building mask, so mask clutter cannot bias it; the 3DGS fine stage's
sub-pixel bias (+0.5 % scale on cluttered masks) is what it is there to remove.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from bim_align.align import sim3
from bim_align.align.confidence import pose_shift_px
from bim_align.align.config import EdgeFitConfig
from bim_align.align.views import TrainView, view_pixels
from bim_align.cameras import Camera
from bim_align.evaluate.edges import DepthBuffer, farthest_depth, feature_edges, unhidden


@dataclass
class EdgeView:
    """One view's pinhole camera, photo gradients and observed inverse depth (0: none) at its working size."""

    camera: Camera
    gx: np.ndarray
    gy: np.ndarray
    inv_depth: np.ndarray | None


@dataclass
class EdgeSamples:
    """Points along the BIM's feature edges (BIM frame) with their edges' unit directions."""

    points: np.ndarray
    directions: np.ndarray


def edge_views(views: list[TrainView], blur_sigma_px: float = 1.0) -> list[EdgeView]:
    """Photo gradients (grey levels in [0, 1] per pixel, Gaussian-smoothed) of each view at its camera's size."""
    out = []
    for v in views:
        cam = v.camera
        img, _, depth = view_pixels(v, cam.width, cam.height)
        g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
        if blur_sigma_px > 0:
            g = cv2.GaussianBlur(g, (0, 0), blur_sigma_px)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        out.append(EdgeView(cam, gx, gy, depth))
    return out


def edge_samples(vertices: np.ndarray, faces: np.ndarray, cfg: EdgeFitConfig) -> EdgeSamples:
    """Feature edges of the BIM sampled every ``diagonal / cfg.samples_per_diagonal`` (at most ``cfg.max_samples``)."""
    import trimesh

    seg = feature_edges(trimesh.Trimesh(vertices, faces, process=False), cfg.feature_angle_deg)
    if len(seg) == 0:
        return EdgeSamples(np.zeros((0, 3)), np.zeros((0, 3)))
    diag = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    d = seg[:, 1] - seg[:, 0]
    length = np.linalg.norm(d, axis=1)
    keep = length > 1e-9 * diag
    seg, d, length = seg[keep], d[keep] / length[keep, None], length[keep]
    step = diag / cfg.samples_per_diagonal
    total = float(np.sum(length)) / step
    if total > cfg.max_samples:
        step *= total / cfg.max_samples
    n = np.maximum(1, np.floor(length / step).astype(int))
    sid = np.repeat(np.arange(len(seg)), n)
    offs = np.concatenate([[0], np.cumsum(n)])
    # samples at the middles of n equal pieces: never on a vertex, where two edges meet
    s = (np.arange(int(offs[-1])) - offs[sid] + 0.5) / n[sid]
    return EdgeSamples(seg[sid, 0] + s[:, None] * (seg[sid, 1] - seg[sid, 0]), d[sid])


_INTERPOLATION = {"linear": cv2.INTER_LINEAR, "cubic": cv2.INTER_CUBIC, "lanczos": cv2.INTER_LANCZOS4}


def _interpolated(a: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation: str) -> np.ndarray:
    """``a`` at pixel-centre coordinates (+0.5 convention), interpolated as ``EdgeFitConfig.interpolation``
    names, 0 outside."""
    mx, my = (x - 0.5).astype(np.float32), (y - 0.5).astype(np.float32)
    return cv2.remap(
        a, mx, my, _INTERPOLATION[interpolation], borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
    )


@dataclass
class _Matches:
    X: np.ndarray
    """[M,3] world points of the matched samples."""
    view: np.ndarray
    n: np.ndarray
    """[M,2] unit image normals."""
    r: np.ndarray
    """[M] signed offset (px) along the normal from the projected sample to the image edge."""
    n_tested: int


def _projected(ev: EdgeView, X: np.ndarray, D: np.ndarray, margin: float):
    """(pixels [N,2], depth [N], unit image normals [N,2], in front and inside the image by ``margin``)."""
    cam = ev.camera
    uv, z = cam.project(X)
    uv2, _ = cam.project(X + D * (1e-3 * np.abs(z))[:, None] / max(cam.K[0, 0], 1.0))
    ok = (z > 0) & np.isfinite(uv).all(1) & np.isfinite(uv2).all(1)
    ok &= (uv[:, 0] > margin) & (uv[:, 0] < cam.width - margin)
    ok &= (uv[:, 1] > margin) & (uv[:, 1] < cam.height - margin)
    du = np.where(ok[:, None], uv2 - uv, 0.0)
    L = np.linalg.norm(du, axis=1)
    ok &= L > 1e-12
    t = du / np.maximum(L, 1e-300)[:, None]
    return uv, z, np.stack([-t[:, 1], t[:, 0]], axis=1), ok


SILHOUETTE, DEPTH_JUMP, CREASE, FLUSH = 1, 2, 3, 4
"""``sample_kinds``' codes (0: not measurable)."""
KIND_NAMES = {SILHOUETTE: "silhouette", DEPTH_JUMP: "depth jump", CREASE: "crease", FLUSH: "flush"}


def sample_kinds(
    views: list[EdgeView], S: EdgeSamples, T: np.ndarray, V: np.ndarray, F: np.ndarray, cfg: EdgeFitConfig
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per view, what image edge each sample draws at pose ``T`` and which way it faces: (kind [N] int8, side [N]).

    Kind 0: not measurable (hidden by the BIM itself, behind a surface the dense depth observed in front, or
    outside the image); ``SILHOUETTE``: one side of it is background; ``DEPTH_JUMP``: both sides are BIM at
    depths apart by the occlusion tolerance; ``CREASE``: another face direction; ``FLUSH``: none of these (an
    element outline on flush faces). Side: +1 where the sample's image normal points to the background or the
    farther surface (of a crease: the face farther at the probe), -1 where it points to the BIM or the nearer
    one, 0 for flush outlines and the unmeasurable.
    """
    X = sim3.apply(T, S.points)
    D = sim3.apply_rotation(T, S.directions)
    buf = DepthBuffer(sim3.apply(T, V), F)
    cos_crease = np.cos(np.radians(cfg.feature_angle_deg))
    out = []
    for ev in views:
        cam = ev.camera
        uv, z, nrm, ok = _projected(ev, X, D, 2.0)
        zmax = farthest_depth(buf.zdepth(cam).astype(np.float32), cfg.window_px)
        ok &= unhidden(uv, z, zmax, cfg.occlusion_tolerance)
        if ev.inv_depth is not None:
            ix = np.clip(np.where(ok, uv[:, 0], 0).astype(int), 0, cam.width - 1)
            iy = np.clip(np.where(ok, uv[:, 1], 0).astype(int), 0, cam.height - 1)
            inv = ev.inv_depth[iy, ix]
            ok &= ~((inv > 0) & (inv * z > 1.0 + cfg.depth_occlusion_tolerance))
            if cfg.require_depth_support:
                ok &= _depth_supported(ev.inv_depth, uv, z, ok, cfg)
        idx = np.flatnonzero(ok)
        za, na = buf.hits(cam, uv[idx] + cfg.probe_px * nrm[idx])
        zb, nb = buf.hits(cam, uv[idx] - cfg.probe_px * nrm[idx])
        fa, fb = np.isfinite(za), np.isfinite(zb)
        both = fa & fb
        with np.errstate(invalid="ignore"):  # inf - inf where a side sees no face: masked by ``both``
            jump = np.abs(np.where(both, za - zb, 0.0)) > cfg.occlusion_tolerance * z[idx]
        crease = np.abs(np.sum(na * nb, axis=1)) < cos_crease
        k = np.full(len(idx), FLUSH, np.int8)
        k[both & crease & ~jump] = CREASE
        k[both & jump] = DEPTH_JUMP
        k[fa != fb] = SILHOUETTE
        side = np.zeros(len(idx))
        side[fa != fb] = np.where(fb[fa != fb], 1.0, -1.0)  # the + side has no face: background
        bent = both & (jump | crease)
        side[bent] = np.where(za[bent] > zb[bent], 1.0, -1.0)
        kind = np.zeros(len(X), np.int8)
        kind[idx] = k
        sides = np.zeros(len(X))
        sides[idx] = side
        out.append((kind, sides))
    return out


def usable_samples(
    views: list[EdgeView], S: EdgeSamples, T: np.ndarray, V: np.ndarray, F: np.ndarray, cfg: EdgeFitConfig
) -> list[np.ndarray]:
    """Per view, the samples [N] bool that can be measured at pose ``T``: unhidden by the BIM itself, not
    behind a surface the dense depth observed in front (an occluder: scaffold, crane, container), and an
    image edge of the BIM there: one side of it is background, a depth jump or another face direction
    (``sample_kinds``; any measurable one without ``cfg.require_image_edge``).

    A mesh's feature edges include element outlines on flush faces (a slab edge in a wall) that draw no
    line in the photo; measured, they would latch onto texture.
    """
    if cfg.require_image_edge:
        return [(k > 0) & (k != FLUSH) for k, _ in sample_kinds(views, S, T, V, F, cfg)]
    return [k > 0 for k, _ in sample_kinds(views, S, T, V, F, cfg)]


def offsets_by_kind(
    views: list[EdgeView],
    S: EdgeSamples,
    T: np.ndarray,
    V: np.ndarray,
    F: np.ndarray,
    cfg: EdgeFitConfig,
    radius: float,
) -> dict[str, np.ndarray]:
    """The image edges found at pose ``T`` within ``radius`` of each measurable sample, per kind of edge
    (``KIND_NAMES``): the signed offset (px) from the projected sample to the photo's edge, positive towards the
    background or the farther surface (flush outlines: along the sample's normal, unsigned). At the true
    pose a kind whose median is off zero is a bias of the detector there (``benchmarks/edge_polish.py
    --by-kind``)."""
    X = sim3.apply(T, S.points)
    D = sim3.apply_rotation(T, S.directions)
    found: dict[str, list[np.ndarray]] = {name: [] for name in KIND_NAMES.values()}
    for ev, (kind, side) in zip(views, sample_kinds(views, S, T, V, F, cfg)):
        idx, _, off, ok = _view_matches(ev, X, D, kind > 0, radius, cfg)
        for code, name in KIND_NAMES.items():
            sel = ok & (kind[idx] == code)
            s = side[idx[sel]]
            found[name].append(off[sel] * np.where(s == 0, 1.0, s))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in found.items()}


def _depth_supported(
    inv_depth: np.ndarray, uv: np.ndarray, z: np.ndarray, ok: np.ndarray, cfg: EdgeFitConfig
) -> np.ndarray:
    """[N] bool: the observed depth within ``support_window_px`` of the sample's pixel puts a surface at its
    depth (relative ``support_tolerance``): the edge was built and seen. A BIM edge of an unbuilt floor,
    of foundations or of a part the cloud never saw has nothing there to draw a line."""
    h, w = inv_depth.shape
    best = np.full(len(z), np.inf)
    r = cfg.support_window_px
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            ix = np.clip(np.where(ok, uv[:, 0], 0).astype(int) + dx, 0, w - 1)
            iy = np.clip(np.where(ok, uv[:, 1], 0).astype(int) + dy, 0, h - 1)
            inv = inv_depth[iy, ix]
            err = np.where(inv > 0, np.abs(inv * z - 1.0), np.inf)
            best = np.minimum(best, err)
    return best <= cfg.support_tolerance


def _view_matches(
    ev: EdgeView, X: np.ndarray, D: np.ndarray, usable: np.ndarray, radius: float, cfg: EdgeFitConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(sample indices tested, their normals, offsets to the image edge (NaN: none found), found mask)."""
    uv, _, nrm_all, ok = _projected(ev, X, D, radius + 2)
    idx = np.flatnonzero(ok & usable)
    nrm = nrm_all[idx]
    k = np.arange(-radius, radius + 1e-9, cfg.search_step_px)
    px = uv[idx, 0:1] + k[None] * nrm[:, 0:1]
    py = uv[idx, 1:2] + k[None] * nrm[:, 1:2]
    gx, gy = _interpolated(ev.gx, px, py, cfg.interpolation), _interpolated(ev.gy, px, py, cfg.interpolation)
    gn = np.abs(gx * nrm[:, 0:1] + gy * nrm[:, 1:2])
    gm = np.sqrt(gx**2 + gy**2)
    score = np.where((gn >= cfg.min_cos * gm) & (gn >= cfg.min_gradient), gn, 0.0)
    rows = np.arange(len(idx))
    j = _chosen_peak(score, k, cfg.peak_ratio)
    found = score[rows, j] > 0 if len(k) else np.zeros(len(idx), bool)
    # sub-sample peak: a parabola through the peak and its neighbours (end of the range: none)
    jl, jr = np.clip(j - 1, 0, len(k) - 1), np.clip(j + 1, 0, len(k) - 1)
    a, b, c = gn[rows, jl], gn[rows, j], gn[rows, jr]
    den = a - 2 * b + c
    frac = np.where((j > 0) & (j < len(k) - 1) & (den < 0), 0.5 * (a - c) / np.where(den < 0, den, -1), 0.0)
    # the vertex lies within half a step of the chosen sample when that is a maximum of the profile; the
    # peak is chosen on the masked score, so a masked neighbour can be higher and the vertex fly off
    frac = np.clip(frac, -0.5, 0.5)
    off = k[j] + frac * cfg.search_step_px
    return idx, nrm, np.where(found, off, np.nan), found


def _chosen_peak(score: np.ndarray, k: np.ndarray, peak_ratio: float) -> np.ndarray:
    """[N] index into ``k`` (offsets along the normal) of each row's image edge: the gradient peak nearest the
    projected sample among those at least ``peak_ratio`` of the row's strongest (1: the strongest).

    The strongest within the radius is often not the BIM's edge: a slab's lit face next to the shadow
    under it, a window frame inside its reveal, draw a stronger line a pixel or two away, and taking it
    pulled the fit off the truth on the tuning runs (zoo 5 and 9, started at the truth)."""
    if len(k) == 0:
        return np.zeros(len(score), int)
    if peak_ratio >= 1.0 or len(k) < 3:
        return np.argmax(score, axis=1)
    pad = np.full((len(score), 1), -1.0)
    left = np.concatenate([pad, score[:, :-1]], axis=1)
    right = np.concatenate([score[:, 1:], pad], axis=1)
    peak = (score > 0) & (score >= left) & (score >= right)
    peak &= score >= peak_ratio * score.max(axis=1, keepdims=True)
    return np.argmin(np.where(peak, np.abs(k)[None, :], np.inf), axis=1)


def _matches(
    views: list[EdgeView],
    S: EdgeSamples,
    T: np.ndarray,
    usable: list[np.ndarray],
    radius: float,
    cfg: EdgeFitConfig,
) -> _Matches:
    X = sim3.apply(T, S.points)
    D = sim3.apply_rotation(T, S.directions)
    Xs, vs, ns, rs, tested = [], [], [], [], 0
    for i, (ev, use) in enumerate(zip(views, usable)):
        idx, nrm, off, found = _view_matches(ev, X, D, use, radius, cfg)
        tested += len(idx)
        Xs.append(X[idx[found]])
        vs.append(np.full(int(found.sum()), i))
        ns.append(nrm[found])
        rs.append(off[found])
    cat = np.concatenate
    return _Matches(cat(Xs), cat(vs), cat(ns), cat(rs), tested)


def tukey_c(cfg: EdgeFitConfig, radius: float) -> float:
    """Tukey's constant (px) at search ``radius``: ``cfg.tukey_c_px`` at the first radius, scaled with it."""
    return cfg.tukey_c_px * radius / max(cfg.radii_px)


def _tukey_weights(r: np.ndarray, c: float) -> np.ndarray:
    u = np.clip(np.abs(r) / c, 0.0, 1.0)
    return (1.0 - u**2) ** 2


def _tukey_cost(r: np.ndarray, c: float, n_tested: int) -> float:
    """Mean Tukey cost over tested samples; a sample with no image edge costs as much as an outlier."""
    u = np.clip(np.abs(r) / c, 0.0, 1.0)
    rho = (c**2 / 6.0) * (1.0 - (1.0 - u**2) ** 3)
    return float((np.sum(rho) + (n_tested - len(r)) * c**2 / 6.0) / max(n_tested, 1))


def _jacobian(views: list[EdgeView], m: _Matches, centre: np.ndarray, L: float) -> np.ndarray:
    """[M,7] d(normal residual)/d(rotation 3, translation/L 3, log scale) of an update about ``centre``."""
    J = np.zeros((len(m.r), 7))
    for i, ev in enumerate(views):
        sel = np.flatnonzero(m.view == i)
        if len(sel) == 0:
            continue
        cam = ev.camera
        Xw = m.X[sel]
        Xc = cam.world_to_cam(Xw)
        x, y, z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
        fx, fy = cam.K[0, 0], cam.K[1, 1]
        Ju = np.zeros((len(sel), 2, 3))
        Ju[:, 0, 0], Ju[:, 0, 2] = fx / z, -fx * x / z**2
        Ju[:, 1, 1], Ju[:, 1, 2] = fy / z, -fy * y / z**2
        JnW = np.einsum("ni,nij,jk->nk", m.n[sel], Ju, cam.R)  # [n,3] d(residual)/d(world point)
        q = Xw - centre
        J[sel, 0:3] = np.cross(q, JnW)  # d/domega of omega x q, dotted with JnW
        J[sel, 3:6] = JnW * L
        J[sel, 6] = np.sum(JnW * q, axis=1)
    return J


def _update(p: np.ndarray, centre: np.ndarray, L: float) -> np.ndarray:
    """The 4x4 similarity of parameters ``p`` (rotation vector, translation / L, log scale) about ``centre``."""
    R, _ = cv2.Rodrigues(p[0:3].reshape(3, 1))
    S = np.eye(4)
    S[:3, :3] = np.exp(p[6]) * R
    S[:3, 3] = centre - S[:3, :3] @ centre + p[3:6] * L
    return S


def _gn_step(views: list[EdgeView], m: _Matches, c: float, centre: np.ndarray, L: float) -> np.ndarray | None:
    """One robust Gauss-Newton step (IRLS, Tukey) on the matches; None when under-determined."""
    if len(m.r) < 20:
        return None
    J = _jacobian(views, m, centre, L)
    w = _tukey_weights(m.r, c)
    # the residual is (projection - image edge) = -offset along the normal
    e = -m.r
    H = (J * w[:, None]).T @ J
    g = (J * w[:, None]).T @ e
    H += 1e-6 * np.trace(H) / 7 * np.eye(7)
    try:
        return -np.linalg.solve(H, g)
    except np.linalg.LinAlgError:
        return None


def fit_edges(
    vertices: np.ndarray,
    faces: np.ndarray,
    T: np.ndarray,
    views: list[EdgeView],
    cfg: EdgeFitConfig,
    samples: EdgeSamples | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Sim(3) update of ``T`` (4x4 BIM->SfM) fitting the BIM's visible edges to the photos' gradients.

    Returns (the fitted matrix, a record: robust cost before/after at the final radius, matches,
    per-view normal RMS). The caller decides whether to keep it (``edge_polish``).
    """
    T = np.asarray(T, np.float64)
    V = np.asarray(vertices, np.float64)
    S = samples if samples is not None else edge_samples(V, faces, cfg)
    Vw = sim3.apply(T, V)
    centre = Vw.mean(axis=0)
    L = float(np.linalg.norm(np.ptp(Vw, axis=0)))
    c_final = tukey_c(cfg, cfg.radii_px[-1])
    # visibility from the start pose only: the fit moves edges by pixels, which changes no z-buffer test
    # that matters and saves one ray cast per view and iteration
    usable = usable_samples(views, S, T, V, faces, cfg)
    T_cur, iters = T.copy(), 0
    for radius in cfg.radii_px:
        c = tukey_c(cfg, radius)
        for _ in range(cfg.iterations):
            m = _matches(views, S, T_cur, usable, radius, cfg)
            p = _gn_step(views, m, c, centre, L)
            if p is None:
                break
            T_cur = _update(p, centre, L) @ T_cur
            iters += 1
            if np.linalg.norm(p) < 1e-7:
                break
    r_final = cfg.radii_px[-1]
    m0 = _matches(views, S, T, usable, r_final, cfg)
    m1 = _matches(views, S, T_cur, usable, r_final, cfg)
    per_view = {}
    for i, ev in enumerate(views):
        r = m1.r[m1.view == i]
        inl = r[np.abs(r) < c_final]
        per_view[ev.camera.name] = {"matches": len(r), "inlier_rms_px": _rms(inl)}
    record = {
        "samples": len(S.points),
        "shift_px": pose_shift_px(T, T_cur, sim3.apply(T, S.points), [ev.camera for ev in views]),
        "iterations": iters,
        "cost_start": _tukey_cost(m0.r, c_final, m0.n_tested),
        "cost_result": _tukey_cost(m1.r, c_final, m1.n_tested),
        "matched_share": float(len(m1.r) / max(m1.n_tested, 1)),
        "inlier_rms_px": _rms(m1.r[np.abs(m1.r) < c_final]),
        "start_inlier_rms_px": _rms(m0.r[np.abs(m0.r) < c_final]),
        "per_view": per_view,
    }
    return T_cur, record


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(r**2))) if len(r) else float("nan")


def split_view_agreement(
    vertices: np.ndarray,
    faces: np.ndarray,
    T: np.ndarray,
    views: list[EdgeView],
    cfg: EdgeFitConfig,
    samples: EdgeSamples | None = None,
) -> float:
    """How far apart (px, over all views) the edge fits on the even and on the odd views end, both from ``T``.

    Two fits on disjoint photos agree to their noise when the edges pin the pose; a view-dependent bias
    (clutter against some facades, a BIM part built differently) pulls them apart. Fine radii only: it
    checks a result, it does not capture one.
    """
    if len(views) < 4:
        return float("nan")
    S = samples if samples is not None else edge_samples(np.asarray(vertices, np.float64), faces, cfg)
    fine = cfg.model_copy(update={"radii_px": list(cfg.radii_px[-2:])})
    Ta, _ = fit_edges(vertices, faces, T, views[0::2], fine, S)
    Tb, _ = fit_edges(vertices, faces, T, views[1::2], fine, S)
    return pose_shift_px(Ta, Tb, sim3.apply(Ta, S.points), [ev.camera for ev in views])
