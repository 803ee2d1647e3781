"""Initial BIM -> as-built alignment (paper section 2.3), plus an up-direction tie-breaker.

As the paper: the scale comes from the spatial extents, the rotation from the 24 axis-aligned
hypotheses of the cube group each refined by PCA, the translation from bounding-box centres, and
the candidate with the largest sum of XY, XZ and YZ footprint IoUs wins. Our precise choices:

* Points: ``cfg.n_samples`` area-weighted samples of the BIM surface; the building cloud
  subsampled to the same number (seeded).
* Scale: ratio of the norms of the *robust principal extents*: each cloud is expressed in its own
  PCA frame, and the extent along each principal axis is the (p, 100-p) percentile range with
  p = ``cfg.extent_percentile``; rotation invariant and insensitive to a few stray points.
* Rotation: with ``E_b`` and ``E_a`` the right-handed PCA frames (columns = principal directions,
  by decreasing variance) of the BIM and the as-built cloud, candidate ``k`` is
  ``R_k = E_a G_k E_b^T`` for the 24 proper rotations ``G_k`` of the cube (signed permutations of
  the axes, det +1). So every hypothesis maps principal directions onto principal directions: the
  cube group enumerates the axis/sign ambiguity of PCA and of the BIM's axis convention.
* Translation: centre of the (percentile-trimmed) bounding box of the scaled, rotated BIM samples
  onto that of the as-built cloud, both boxes taken in the as-built PCA frame.
* Score: the XY, XZ and YZ planes are those of the as-built cloud's PCA frame (the SfM frame's axes
  are arbitrary; in the principal frame the footprints are the building's plan and elevations).
  The raster covers the union of both clouds' boxes with ``cfg.footprint_resolution`` cells along
  its longest side; both occupancy images get the same binary closing to fill sampling gaps.
* Beyond the paper, measured necessary: both clouds are voxel-thinned to even density first
  (``cfg.uniform_cells``; MVS density follows visibility, BIM samples follow area), and the best
  ``cfg.refine_top`` candidates get a coordinate search over small rotations
  (``cfg.refine_steps_deg``) on the same footprint score: with two near-equal eigenvalues the PCA
  directions of a partial cloud were off by up to 31 degrees on test buildings, the search brought
  them within 5. ``refine_steps_deg=[]`` and ``uniform_cells=0`` give the paper's method alone.
* Beyond the paper (``cfg.use_up_prior``): the reconstruction's up direction (the building's
  ground-plane normal, else the cameras' mean image-up, else the direction from the building to
  the cameras) breaks ties: among candidates within ``cfg.tie_tolerance`` of the best score, the
  one that maps the BIM's up axis closest to it wins. Without a known BIM up axis the prior is
  skipped and the run records why.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from itertools import permutations, product
from typing import Any

import numpy as np

from bim_align.align import sim3
from bim_align.align.config import IcpConfig, InitConfig, VerifyConfig
from bim_align.align.icp import icp_with_scale
from bim_align.align.sampling import sample_surface
from bim_align.align.up_axis import AsBuiltUp, BimUp
from bim_align.align.verify import BimDepth, Evidence, Verifier, visible_samples
from bim_align.artifacts import (
    AlignmentArtifact,
    BimArtifact,
    BuildingCloudArtifact,
    InitCandidate,
    ReconstructionArtifact,
    SurveyArtifact,
)
from bim_align.errors import InputError
from bim_align.geometry import median_spacing, ransac_plane
from bim_align.run_folder import RunFolder


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations of the cube: signed permutation matrices with det +1, [24,3,3].

    Index 0 is the identity; the order is fixed (it is the ``rotation_index`` of the artifact).
    """
    out = []
    for perm in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            G = np.zeros((3, 3))
            G[np.arange(3), perm] = signs
            if np.linalg.det(G) > 0:
                out.append(G)
    return np.stack(out)  # the identity comes first: permutation (0, 1, 2) with signs (+, +, +)


def voxel_thin(P: np.ndarray, cells: int) -> np.ndarray:
    """One point (the first) per voxel of size longest-extent / ``cells``; ``cells <= 0`` keeps all."""
    if cells <= 0 or len(P) == 0:
        return P
    ext = float((P.max(0) - P.min(0)).max())
    if ext <= 0:
        return P
    key = np.floor((P - P.min(0)) / (ext / cells)).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return P[np.sort(first)]


def principal_frame(P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroid, E) with E's columns the principal directions by decreasing variance, det E = +1."""
    mu = P.mean(0)
    _, V = np.linalg.eigh(np.cov((P - mu).T))
    E = V[:, ::-1].copy()
    if np.linalg.det(E) < 0:
        E[:, 2] *= -1
    return mu, E


def robust_extent(P: np.ndarray, E: np.ndarray, pct: float) -> np.ndarray:
    """Percentile range of ``P`` along each column of ``E``."""
    Q = P @ E
    return np.percentile(Q, 100.0 - pct, axis=0) - np.percentile(Q, pct, axis=0)


def _box_centre(Q: np.ndarray, pct: float) -> np.ndarray:
    return 0.5 * (np.percentile(Q, pct, axis=0) + np.percentile(Q, 100.0 - pct, axis=0))


def footprint_ious(
    A: np.ndarray,
    B: np.ndarray,
    resolution: int,
    closing: int = 1,
    planes: tuple[tuple[int, int], ...] = ((0, 1), (0, 2), (1, 2)),
) -> np.ndarray:
    """IoUs of the XY, XZ and YZ (or ``planes``) binary footprints of two point sets given in the same frame."""
    import cv2

    kernel = np.ones((3, 3), np.uint8)
    lo = np.minimum(A.min(0), B.min(0))
    hi = np.maximum(A.max(0), B.max(0))
    cell = float((hi - lo).max()) / max(int(resolution), 1)
    if cell <= 0:
        return np.zeros(3)
    shape = np.maximum(np.ceil((hi - lo) / cell).astype(int), 1) + 1
    ia = np.minimum(((A - lo) / cell).astype(int), shape - 1)
    ib = np.minimum(((B - lo) / cell).astype(int), shape - 1)
    out = []
    for ax in planes:
        grids = []
        for idx in (ia, ib):
            g = np.zeros((shape[ax[0]], shape[ax[1]]), dtype=np.uint8)
            g[idx[:, ax[0]], idx[:, ax[1]]] = 1
            if closing > 0:
                # OpenCV's default border neither dilates nor erodes from outside the raster.
                g = cv2.morphologyEx(g, cv2.MORPH_CLOSE, kernel, iterations=closing)
            grids.append(g.astype(bool))
        union = np.logical_or(*grids).sum()
        out.append(np.logical_and(*grids).sum() / union if union else 0.0)
    return np.asarray(out, dtype=np.float64)


@dataclass
class InitResult:
    T: np.ndarray
    """Chosen BIM -> SfM similarity."""
    scale: float
    best_index: int
    """Index into ``candidates`` of the best of the 24 cube hypotheses (after the up tie-break)."""
    candidates: list[dict] = field(default_factory=list)
    """All 24: rotation_index, score, ious, up_cos (when the prior is known), matrix."""
    info: dict = field(default_factory=dict)
    method: str = "pca24"
    """"pca24": ``T`` is ``candidates[best_index]``; "up_yaw": ``T`` is ``search["T"]``."""
    search: dict = field(default_factory=dict)
    """The up-constrained yaw search's result when it ran: yaw_deg, score, ious, scale, T."""


def initial_alignment(
    bim_points: np.ndarray,
    asbuilt_points: np.ndarray,
    cfg: InitConfig,
    up_bim: np.ndarray | None = None,
    up_sfm: np.ndarray | None = None,
    up_yaw: bool = True,
) -> InitResult:
    """The paper's initial alignment on two point sets (pure). Up vectors are optional (the prior);
    with both given, ``cfg.up_yaw_search`` and ``up_yaw`` (the caller's trust in ``up_sfm``), the
    up-constrained yaw search chooses the matrix."""
    B = np.asarray(bim_points, dtype=np.float64)
    A = np.asarray(asbuilt_points, dtype=np.float64)
    if len(B) < 10 or len(A) < 10:
        raise InputError(
            f"initial alignment needs at least 10 points on each side (BIM {len(B)}, as-built {len(A)})"
        )
    pct = cfg.extent_percentile
    # MVS density follows how often a surface was seen, the BIM samples follow area: thin both to
    # one point per voxel so PCA, extents and boxes compare like with like.
    B = voxel_thin(B, cfg.uniform_cells)
    A = voxel_thin(A, cfg.uniform_cells)
    _, E_b = principal_frame(B)
    _, E_a = principal_frame(A)
    ext_b = robust_extent(B, E_b, pct)
    ext_a = robust_extent(A, E_a, pct)
    if np.linalg.norm(ext_b) <= 0 or np.linalg.norm(ext_a) <= 0:
        raise InputError("initial alignment: the BIM or the as-built cloud has zero extent")
    s = float(np.linalg.norm(ext_a) / np.linalg.norm(ext_b))

    Qa = A @ E_a  # as-built in its principal frame: the frame of boxes and footprints
    ca = _box_centre(Qa, pct)
    use_prior = cfg.use_up_prior and up_bim is not None and up_sfm is not None
    cands = []
    for k, G in enumerate(cube_rotations()):
        R = E_a @ G @ E_b.T
        Qb = s * (B @ R.T) @ E_a
        t_pf = ca - _box_centre(Qb, pct)  # in the principal frame
        Qb = Qb + t_pf
        ious = footprint_ious(Qa, Qb, cfg.footprint_resolution, cfg.footprint_closing)
        t = E_a @ t_pf
        cands.append(
            {
                "rotation_index": k,
                "score": float(ious.sum()),
                "ious": [float(x) for x in ious],
                "T": sim3.sim3_matrix(s, R, t),
            }
        )
    scores = np.array([c["score"] for c in cands])
    best = int(np.argmax(scores))
    if cfg.refine_steps_deg:
        # PCA directions of a partial, unevenly dense cloud differ from the BIM's by up to tens of
        # degrees when two eigenvalues are close; a local search on the same footprint score
        # recovers that without changing the candidate ranking's meaning (beyond the paper).
        order = np.argsort(-scores)[: max(1, cfg.refine_top)]
        for i in order:
            cands[i] = _refine_candidate(cands[i], B, Qa, E_a, ca, s, cfg)
        scores = np.array([c["score"] for c in cands])
        best = int(np.argmax(scores))
    if use_prior:
        ub = np.asarray(up_bim, float) / np.linalg.norm(up_bim)
        us = np.asarray(up_sfm, float) / np.linalg.norm(up_sfm)
        for c in cands:
            c["up_cos"] = float(sim3.decompose_sim3(c["T"])[1] @ ub @ us)
    info = {
        "scale": s,
        "extent_bim": ext_b.tolist(),
        "extent_asbuilt": ext_a.tolist(),
        "eigen_ratio_asbuilt": _eigen_ratios(A),
        "eigen_ratio_bim": _eigen_ratios(B),
        "best_by_score": best,
        "up_prior": bool(use_prior),
    }
    if use_prior:
        tied = np.flatnonzero(scores >= scores[best] - cfg.tie_tolerance)
        info["tied"] = [int(i) for i in tied]
        best = int(max(tied, key=lambda i: (cands[i]["up_cos"], scores[i])))
    info["chosen"] = best
    if use_prior and cfg.up_yaw_search and up_yaw:
        found = up_yaw_search(B, A, s, np.asarray(up_bim, float), np.asarray(up_sfm, float), cfg)
        info["method"] = "up_yaw"
        return InitResult(found["T"], found["scale"], best, cands, info, "up_yaw", found)
    info["method"] = "pca24"
    return InitResult(cands[best]["T"], s, best, cands, info)


def gravity_frame(up: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Right-handed frame (columns x, y, z) with z = ``up`` and x the principal horizontal direction of P."""
    z = up / np.linalg.norm(up)
    H = P - P.mean(0)
    H = H - np.outer(H @ z, z)
    _, V = np.linalg.eigh(np.cov(H.T))
    x = V[:, -1] - (V[:, -1] @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], 1)


class _YawFit:
    """The BIM turned about the as-built up: footprint score, scale and pose per yaw (gravity frames)."""

    def __init__(
        self,
        B: np.ndarray,
        A: np.ndarray,
        up_bim: np.ndarray,
        up_sfm: np.ndarray,
        cfg: InitConfig,
        upper: float = 0.0,
    ):
        self.cfg = cfg
        self.upper = upper
        self.pct = cfg.extent_percentile
        self.Fa = gravity_frame(up_sfm, A)
        self.Fb = gravity_frame(up_bim, B)
        self.Qa = A @ self.Fa
        self.ca = _box_centre(self.Qa, self.pct)
        self.Bf = B @ self.Fb  # BIM in its own gravity frame: a yaw about z maps it into the as-built's
        self.a_up, self.b_up = self._upper(self.Qa[:, 2]), self._upper(self.Bf[:, 2])

    def _upper(self, h: np.ndarray) -> np.ndarray:
        """Points above ``upper`` of the (percentile-trimmed) height range."""
        lo, hi = np.percentile(h, self.pct), np.percentile(h, 100 - self.pct)
        return h >= lo + self.upper * (hi - lo)

    def evaluate(self, yaw: float, s: float) -> tuple[float, np.ndarray, np.ndarray]:
        Qb = s * (self.Bf @ _axis_rotation(2, yaw).T)
        t = self.ca - _box_centre(Qb, self.pct)
        res, closing = self.cfg.footprint_resolution, self.cfg.footprint_closing
        if self.upper > 0:
            plan = footprint_ious(self.Qa[self.a_up], (Qb + t)[self.b_up], res, closing, ((0, 1),))
            ious = np.concatenate([plan, footprint_ious(self.Qa, Qb + t, res, closing, ((0, 2), (1, 2)))])
        else:
            ious = footprint_ious(self.Qa, Qb + t, res, closing)
        return float(ious.sum()), ious, t

    def climb(self, yaw: float, s: float, steps: list[float]) -> tuple[float, float]:
        best = self.evaluate(yaw, s)[0]
        for step in steps:
            improved = True
            while improved:
                improved = False
                for sign in (1.0, -1.0):
                    sc = self.evaluate(yaw + sign * step, s)[0]
                    if sc > best + 1e-9:
                        best, yaw, improved = sc, yaw + sign * step, True
        return best, yaw

    @property
    def step(self) -> float:
        return max(float(self.cfg.yaw_step_deg), 0.1)

    @property
    def fine_steps(self) -> list[float]:
        return [d for d in self.cfg.refine_steps_deg if d < self.step] or [self.step / 4]

    def sweep(self, s: float) -> list[tuple[float, float]]:
        """(score, yaw) over the full turn, in yaw order."""
        return [(self.evaluate(y, s)[0], float(y)) for y in np.arange(0.0, 360.0, self.step)]

    def scale_at(self, yaw: float) -> float:
        """Scale from both clouds' extents along common axes (the BIM turned into the as-built gravity frame);
        with ``upper`` the horizontal extents of the upper parts only (the height of a BIM includes what is
        below the ground, its plan below the ground may be wider)."""
        Qb = self.Bf @ _axis_rotation(2, yaw).T
        Qa = self.Qa
        if self.upper > 0:
            Qa, Qb = Qa[self.a_up, :2], Qb[self.b_up, :2]
        ext_a = np.percentile(Qa, 100 - self.pct, 0) - np.percentile(Qa, self.pct, 0)
        ext_b = np.percentile(Qb, 100 - self.pct, 0) - np.percentile(Qb, self.pct, 0)
        return float(np.linalg.norm(ext_a) / np.linalg.norm(ext_b))

    def plan_scale(self) -> float | None:
        """Yaw-free scale for the sweep: the upper parts' horizontal principal extents (None when off)."""
        if self.upper <= 0:
            return None
        ext = []
        for Q in (self.Qa[self.a_up, :2], self.Bf[self.b_up, :2]):
            Q = Q - Q.mean(0)
            _, V = np.linalg.eigh(np.cov(Q.T))
            P = Q @ V
            ext.append(np.linalg.norm(np.percentile(P, 100 - self.pct, 0) - np.percentile(P, self.pct, 0)))
        return float(ext[0] / max(ext[1], 1e-300))

    def fit(self, yaw: float, s0: float) -> dict:
        """Local climb from ``yaw`` at ``s0``, scale from extents at the result, climb again at that scale."""
        _, yaw = self.climb(yaw, s0, self.fine_steps)
        s = self.scale_at(yaw)
        score, yaw = self.climb(yaw, s, self.fine_steps[-2:])
        _, ious, t = self.evaluate(yaw, s)
        R = self.Fa @ _axis_rotation(2, yaw) @ self.Fb.T
        return {
            "yaw_deg": float(yaw % 360.0),
            "score": score,
            "ious": [float(x) for x in ious],
            "scale": s,
            "T": sim3.sim3_matrix(s, R, self.Fa @ t),
        }


def up_yaw_search(
    B: np.ndarray, A: np.ndarray, s0: float, up_bim: np.ndarray, up_sfm: np.ndarray, cfg: InitConfig
) -> dict:
    """Rotation constrained to map ``up_bim`` onto ``up_sfm``; the yaw about it maximises the footprint score.

    Footprints are taken in the as-built gravity frame (plan = XY, elevations = XZ and YZ). After
    the yaw is found the scale is re-estimated from both clouds' percentile extents along the same
    (gravity-frame) axes, which is far less biased than comparing extents along each cloud's own
    principal axes, and the yaw is refined at that scale.
    """
    fit = _YawFit(B, A, np.asarray(up_bim, float), np.asarray(up_sfm, float), cfg)
    sweep = sorted(fit.sweep(s0), reverse=True)
    _, yaw = max(fit.climb(y, s0, fit.fine_steps) for _, y in sweep[: max(1, cfg.refine_top)])
    found = fit.fit(yaw, s0)
    found.update({"scale_pca": s0, "sweep_best": [[round(sc, 4), y] for sc, y in sweep[:5]]})
    return found


def yaw_hypotheses(
    B: np.ndarray, A: np.ndarray, s0: float, up_bim: np.ndarray, up_sfm: np.ndarray, cfg: InitConfig
) -> list[dict]:
    """The up-consistent candidates: the best ``cfg.yaw_peaks`` distinct peaks of the yaw sweep, each with
    its 90, 180 and 270-degree turns (a near-square plan, a facade's back), each climbed locally."""
    fit = _YawFit(B, A, np.asarray(up_bim, float), np.asarray(up_sfm, float), cfg, cfg.plan_upper_fraction)
    s0 = fit.plan_scale() or s0
    sweep = fit.sweep(s0)
    n = len(sweep)
    peaks = sorted(
        ((sc, y) for i, (sc, y) in enumerate(sweep) if sc >= sweep[i - 1][0] and sc >= sweep[(i + 1) % n][0]),
        reverse=True,
    )
    chosen: list[float] = []
    for _, y in peaks:
        # a peak a quarter turn from one already chosen is among its turns
        if all(min((y - c) % 90.0, (c - y) % 90.0) > 10.0 for c in chosen):
            chosen.append(y)
        if len(chosen) >= max(1, cfg.yaw_peaks):
            break
    out: list[dict] = []
    for peak, y in enumerate(chosen):
        for turn in (0.0, 90.0, 180.0, 270.0):
            found = fit.fit(y + turn, s0)
            if any(
                min((found["yaw_deg"] - o["yaw_deg"]) % 360, (o["yaw_deg"] - found["yaw_deg"]) % 360) < 3.0
                for o in out
            ):
                continue
            out.append({**found, "peak": peak, "turn_deg": turn})
    return out


def facade_hypotheses(
    B: np.ndarray,
    A: np.ndarray,
    bim_up: BimUp,
    thin: int,
    up_sfm: np.ndarray,
    toward: np.ndarray,
    cfg: InitConfig,
    seed: int = 0,
) -> list[dict]:
    """Poses of a facade-only BIM (thin along axis ``thin``): its plane onto each of the as-built's
    ``cfg.facade_planes`` largest vertical planes facing the cameras (``toward``: their mean centre),
    each BIM up hypothesis in the plane onto the as-built up, both faces of the BIM to the front;
    scale and centre from the in-plane extents of the BIM and of the plane's inliers.

    A facade's footprints are a line: the footprint search cannot place it, and the whole as-built
    building (sides, roof) is more than the BIM's extents hold.
    """
    up = np.asarray(up_sfm, np.float64) / np.linalg.norm(up_sfm)
    pct = cfg.extent_percentile
    diag = float(np.linalg.norm(np.ptp(A, axis=0)))
    rest, planes = A, []
    for _ in range(3 * cfg.facade_planes):
        if len(rest) < 100 or len(planes) >= cfg.facade_planes:
            break
        model, inl = ransac_plane(rest, 0.01 * diag, 500, seed=seed)
        n = model[:3].copy()
        P = rest[inl]
        rest = np.delete(rest, inl, axis=0)
        if abs(n @ up) > np.sin(np.radians(15.0)) or len(P) < 50:
            continue  # not a wall
        n = n - (n @ up) * up
        n /= np.linalg.norm(n)
        planes.append((n if n @ (toward - P.mean(0)) > 0 else -n, P))
    e_thin = np.eye(3)[thin]
    out = []
    for k, (n_a, P) in enumerate(planes):
        w_a = np.cross(up, n_a)
        Qa = P @ np.stack([w_a, up], 1)
        ext_a = np.percentile(Qa, 100 - pct, 0) - np.percentile(Qa, pct, 0)
        c_a = _box_centre(Qa, pct)
        d_a = float(np.median(P @ n_a))
        for h, up_b in enumerate(bim_up.hypotheses):
            if abs(up_b @ e_thin) > 0.5:
                continue  # this up would stand the facade on its face
            for front in (1.0, -1.0):
                n_b = front * e_thin
                w_b = np.cross(up_b, n_b)
                R = np.stack([w_a, up, n_a], 1) @ np.stack([w_b, up_b, n_b], 1).T
                Qb = B @ np.stack([w_b, up_b], 1)
                ext_b = np.percentile(Qb, 100 - pct, 0) - np.percentile(Qb, pct, 0)
                s = float(np.linalg.norm(ext_a) / max(np.linalg.norm(ext_b), 1e-300))
                target = c_a[0] * w_a + c_a[1] * up + d_a * n_a  # the plane's centre
                source = R @ (_box_centre(Qb, pct) @ np.stack([w_b, up_b]) + float(np.median(B @ n_b)) * n_b)
                out.append(
                    {
                        "up_hypothesis": h,
                        "plane": k,
                        "front": front,
                        "T": sim3.sim3_matrix(s, R, target - s * source),
                    }
                )
    return out


def _axis_rotation(axis: int, deg: float) -> np.ndarray:
    c, sn = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    M = np.eye(3)
    M[i, i] = M[j, j] = c
    M[i, j], M[j, i] = -sn, sn
    return M


def _refine_candidate(
    c: dict, B: np.ndarray, Qa: np.ndarray, E_a: np.ndarray, ca: np.ndarray, s: float, cfg: InitConfig
) -> dict:
    """Coordinate search over small rotations about the as-built principal axes, maximising the score."""
    R0 = sim3.decompose_sim3(c["T"])[1]
    Rp = E_a.T @ R0  # BIM -> principal frame
    pct = cfg.extent_percentile

    def evaluate(Rp: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        Qb = s * (B @ Rp.T)
        t_pf = ca - _box_centre(Qb, pct)
        ious = footprint_ious(Qa, Qb + t_pf, cfg.footprint_resolution, cfg.footprint_closing)
        return float(ious.sum()), ious, t_pf

    best, ious, t_pf = evaluate(Rp)
    score0 = best
    for step in cfg.refine_steps_deg:
        improved = True
        while improved:
            improved = False
            for axis in range(3):
                for sign in (1.0, -1.0):
                    Rn = _axis_rotation(axis, sign * step) @ Rp
                    sc, io, tp = evaluate(Rn)
                    if sc > best + 1e-9:
                        best, ious, t_pf, Rp, improved = sc, io, tp, Rn, True
    R = E_a @ Rp
    out = dict(c)
    out.update(
        {
            "score": best,
            "ious": [float(x) for x in ious],
            "T": sim3.sim3_matrix(s, R, E_a @ t_pf),
            "score_pca": score0,
            "refined_deg": sim3.rotation_angle_deg(R, R0),
        }
    )
    return out


def _eigen_ratios(P: np.ndarray) -> list[float]:
    """sigma2/sigma1 and sigma3/sigma2: near 1 means PCA directions are ill-defined in that plane."""
    w = np.sort(np.linalg.eigvalsh(np.cov((P - P.mean(0)).T)))[::-1]
    return [float(np.sqrt(w[1] / w[0])), float(np.sqrt(w[2] / max(w[1], 1e-300)))]


def _read_points(building: BuildingCloudArtifact) -> np.ndarray:
    import open3d as o3d

    path = (
        building.path("building")
        if "building" in building.files
        else next(iter(building.files.values())).resolve(building.run_dir)
    )
    pc = o3d.io.read_point_cloud(str(path))
    P = np.asarray(pc.points, dtype=np.float64)
    if len(P) == 0:
        raise InputError(f"{path}: the building cloud is empty; check the building extraction stage")
    return P


def pose_footprint(B: np.ndarray, A: np.ndarray, E_a: np.ndarray, T: np.ndarray, cfg: InitConfig) -> float:
    """The paper's footprint score of pose ``T``, in the as-built principal frame ``E_a``."""
    return float(
        footprint_ious(A @ E_a, sim3.apply(T, B) @ E_a, cfg.footprint_resolution, cfg.footprint_closing).sum()
    )


def distinct(T1: np.ndarray, T2: np.ndarray, centre: np.ndarray, scale: float, cfg: VerifyConfig) -> bool:
    """Two poses are different answers: their rotations or scales differ materially, or they place the
    BIM differently at the building (``centre``, SfM frame) by more than ``distinct_scale`` of ``scale``.

    Judged at the building, not by the matrices' translations: a BIM far from its origin turns a
    tenth of a degree into metres of translation.
    """
    d = sim3.sim3_difference(T1, T2)
    c = np.asarray(centre, np.float64)
    shift = float(np.linalg.norm(sim3.apply(np.asarray(T1) @ sim3.invert_sim3(T2), c) - c))
    return bool(
        d["rotation_deg"] > cfg.distinct_deg
        or abs(d["scale_ratio"] - 1.0) > cfg.distinct_scale
        or shift > cfg.distinct_scale * scale
    )


def _cheap_icp(
    B: np.ndarray,
    N: np.ndarray,
    A: np.ndarray,
    T0: np.ndarray,
    icp_cfg: IcpConfig,
    spacing: float | None = None,
) -> np.ndarray:
    """ICP with scale from ``T0``, or ``T0`` when ICP slid into a degenerate similarity."""
    try:
        T, _ = icp_with_scale(B, A, T0, icp_cfg, source_normals=N, spacing=spacing)
        ratio = sim3.decompose_sim3(T)[0] / sim3.decompose_sim3(T0)[0]
    except (ValueError, InputError):
        return T0
    return T if np.isfinite(T).all() and 0.5 < ratio < 2.0 else T0


def _icp_on_built(
    B: np.ndarray,
    N: np.ndarray,
    A: np.ndarray,
    T: np.ndarray,
    ev: Evidence,
    bim: BimDepth,
    icp_cfg: IcpConfig,
    spacing: float | None,
) -> np.ndarray:
    """ICP from a pose already near (a grounded variant) on the BIM samples some camera sees, those above the
    as-built top (not built yet) left out: as targets they pull the scale up."""
    keep = visible_samples(ev, bim, T, B, N)
    if ev.top is not None:
        keep &= ~ev.top.above(sim3.apply(T, B), ev.tol)
    return _cheap_icp(B[keep], N[keep], A, T, icp_cfg, spacing) if keep.sum() >= 30 else T


def refit_visible(
    B: np.ndarray,
    N: np.ndarray,
    A: np.ndarray,
    T: np.ndarray,
    ev: Evidence,
    bim: BimDepth,
    cfg: InitConfig,
    icp_cfg: IcpConfig,
    spacing: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Scale and centre from the BIM parts some camera can see under the pose, then ICP on them; repeated.

    A basement, foundations, the hidden side of a facade or floors outside every view have no
    counterpart in the as-built cloud: counted in the extents they bias the scale and the centre.
    """
    pct = cfg.extent_percentile
    frame = gravity_frame(ev.ground[:3], A) if ev.ground is not None else principal_frame(A)[1]
    Qa = voxel_thin(A, cfg.uniform_cells) @ frame
    ext_a = np.percentile(Qa, 100 - pct, 0) - np.percentile(Qa, pct, 0)
    rounds: list[dict] = []
    prev: np.ndarray | None = None
    for _ in range(max(0, cfg.refit_iterations)):
        vis = visible_samples(ev, bim, T, B, N)
        if vis.sum() < 30:
            rounds.append({"visible": int(vis.sum()), "stopped": "too few visible samples"})
            break
        if prev is not None and np.mean(vis != prev) < 0.01:
            break
        s, R, _ = sim3.decompose_sim3(T)
        Qb = voxel_thin(B[vis] @ R.T, cfg.uniform_cells) @ frame
        ext_b = np.percentile(Qb, 100 - pct, 0) - np.percentile(Qb, pct, 0)
        s_new = float(np.linalg.norm(ext_a) / max(np.linalg.norm(ext_b), 1e-300))
        t_new = frame @ (_box_centre(Qa, pct) - s_new * _box_centre(Qb, pct))
        T = _cheap_icp(B[vis], N[vis], A, sim3.sim3_matrix(s_new, R, t_new), icp_cfg, spacing)
        s_icp = sim3.decompose_sim3(T)[0]
        rounds.append({"visible": float(vis.mean()), "scale_from_extents": s_new, "scale_after_icp": s_icp})
        if abs(s_icp / s - 1.0) < 0.005:  # the scale has settled: the visible set will not change much
            break
        prev = vis
    return T, {"rounds": rounds}


def _up_consistent(T: np.ndarray, bim_up: BimUp, sfm_up: AsBuiltUp, min_cos: float = 0.7) -> bool:
    """Whether pose ``T`` maps some BIM up hypothesis near the as-built up (True when either is unknown)."""
    if sfm_up.up is None or not bim_up.hypotheses:
        return True
    R = sim3.decompose_sim3(T)[1]
    return any(float((R @ h) @ sfm_up.up) >= min_cos for h in bim_up.hypotheses)


@dataclass
class VerifiedInit:
    T: np.ndarray
    """The chosen BIM -> SfM similarity."""
    best: int
    """Index of the chosen candidate."""
    candidates: list[dict]
    """Every candidate: kind, start and refined matrices, footprint score, verification terms, score."""
    margin: float
    """Chosen score minus the best materially different candidate's (inf when there is none)."""
    runner_up: int | None
    info: dict = field(default_factory=dict)


def verified_initial_alignment(
    vertices: np.ndarray,
    faces: np.ndarray,
    asbuilt: np.ndarray,
    verifier: Verifier,
    cfg: InitConfig,
    bim_up: BimUp,
    sfm_up: AsBuiltUp,
    seed: int = 0,
) -> VerifiedInit:
    """Hypothesise, refine each by cheap ICP with scale, verify against the photos, keep the best (pure).

    Candidates: the paper's 24 PCA hypotheses, and with a trusted as-built up the yaw peaks (and
    their quarter turns) for every BIM up hypothesis, each of these at ``cfg.scale_factors`` of its scale.
    The ``cfg.refit_top`` best distinct ones are re-fitted on the BIM parts the cameras can see.
    """
    t0 = time.perf_counter()
    A = np.asarray(asbuilt, np.float64)
    B, _, N = sample_surface(vertices, faces, cfg.n_samples, seed=seed)
    up_known = bim_up.hypotheses[0] if bim_up.sign_settled else None
    base = initial_alignment(B, A, cfg, up_known, sfm_up.up, up_yaw=False)
    with_scales, yaw_T = _hypotheses(B, A, base, verifier, cfg, bim_up, sfm_up, seed)
    t_hyp = time.perf_counter() - t0

    rng = np.random.default_rng(seed)
    pick_b = rng.choice(len(B), min(len(B), cfg.candidate_icp_samples), replace=False)
    Ai = (
        A
        if len(A) <= cfg.candidate_icp_samples
        else A[rng.choice(len(A), cfg.candidate_icp_samples, replace=False)]
    )
    icp_cfg = IcpConfig(max_iterations=cfg.candidate_icp_iterations, n_samples=cfg.candidate_icp_samples)
    spacing = median_spacing(Ai, sample=5000)  # the query sample the candidate ICP was tuned with
    fit = _CandidateFit(B[pick_b], N[pick_b], Ai, verifier, cfg, icp_cfg, spacing)
    cands = _refined_candidates(with_scales, bool(yaw_T), fit, bim_up, sfm_up)
    t_icp = time.perf_counter() - t0 - t_hyp
    _refit_best(cands, B, fit)
    t_refit = time.perf_counter() - t0 - t_hyp - t_icp

    best, runner, margin, tie_break = _choose(cands, B, verifier, up_known, bim_up, sfm_up)
    ev = verifier.evidence
    info = {
        "n_candidates": len(cands),
        "evidence": {
            "source": ev.source,
            **ev.info,
            "scale": ev.scale,
            "tol": ev.tol,
            "centre": ev.centre.tolist(),
        },
        "time_s": {
            "hypotheses": round(t_hyp, 3),
            "icp_and_verify": round(t_icp, 3),
            "refit": round(t_refit, 3),
        },
        "scale_pca": base.scale,
        "pca_best_by_footprint": base.info.get("best_by_score"),
    }
    if tie_break and "chosen" in tie_break:
        info["ground_tie_break"] = tie_break
    return VerifiedInit(cands[best]["T"], best, cands, margin, runner, info)


def _hypotheses(
    B: np.ndarray,
    A: np.ndarray,
    base: InitResult,
    verifier: Verifier,
    cfg: InitConfig,
    bim_up: BimUp,
    sfm_up: AsBuiltUp,
    seed: int,
) -> tuple[list[dict], list[np.ndarray]]:
    """The candidates' starts (PCA, facade planes, up-consistent yaws; each at its start scales) and the
    up-consistent starts' matrices."""
    vcfg, ev = verifier.cfg, verifier.evidence
    starts: list[dict] = [
        {"kind": "pca24", "rotation_index": c["rotation_index"], "footprint_start": c["score"], "T0": c["T"]}
        for c in base.candidates
    ]
    Bt, At = voxel_thin(B, cfg.uniform_cells), voxel_thin(A, cfg.uniform_cells)
    if cfg.up_yaw_search and sfm_up.trusted:
        thin = bim_up.evidence.get("thin_axes") or []
        thin = [str(bim_up.evidence["surface_facing"])[-1]] if bim_up.evidence.get("surface_facing") else thin
        facades: list[dict] = []
        if thin and cfg.facade_planes > 0:
            toward = np.mean([c.center for c in ev.cameras], axis=0)
            facades = facade_hypotheses(Bt, At, bim_up, "xyz".index(thin[0]), sfm_up.up, toward, cfg, seed)
        for f in facades:
            starts.append(
                {
                    "kind": "facade",
                    **{k: f[k] for k in ("up_hypothesis", "plane", "front")},
                    "footprint_start": 0.0,
                    "T0": f["T"],
                }
            )
        for h, up_b in enumerate(bim_up.hypotheses):
            if facades and abs(up_b @ np.eye(3)["xyz".index(thin[0])]) < 0.5:
                continue  # an up in the facade's plane: the plane hypotheses place it, the footprints cannot
            for y in yaw_hypotheses(Bt, At, base.scale, up_b, sfm_up.up, cfg):
                starts.append(
                    {
                        "kind": "up_yaw",
                        "up_hypothesis": h,
                        "yaw_deg": y["yaw_deg"],
                        "peak": y["peak"],
                        "turn_deg": y["turn_deg"],
                        "footprint_start": y["score"],
                        "T0": y["T"],
                    }
                )
    # A PCA hypothesis next to an up-consistent one is the same start: one ICP basin, one candidate.
    yaw_T = [c["T0"] for c in starts if c["kind"] in ("up_yaw", "facade")]
    starts = [
        c
        for c in starts
        if c["kind"] != "pca24"
        or all(sim3.rotation_angle_deg(c["T0"], T) > 2 * vcfg.distinct_deg for T in yaw_T)
    ]
    centre = _box_centre(A, cfg.extent_percentile)
    with_scales = []
    for c in starts:
        for f in cfg.scale_factors if c["kind"] == "up_yaw" else [1.0]:
            M = sim3.sim3_matrix(f, np.eye(3), centre - f * centre)
            with_scales.append({**c, "scale_factor": f, "T0": M @ c["T0"]})
    return with_scales, yaw_T


@dataclass
class _CandidateFit:
    """What every candidate's cheap refinement shares: the BIM samples and normals, the cloud sample, the
    verifier, the configs and the cloud sample's spacing."""

    B: np.ndarray
    N: np.ndarray
    A: np.ndarray
    verifier: Verifier
    cfg: InitConfig
    icp_cfg: IcpConfig
    spacing: float

    def refit(self, T: np.ndarray) -> tuple[np.ndarray, dict]:
        ev, bim = self.verifier.evidence, self.verifier.bim
        return refit_visible(self.B, self.N, self.A, T, ev, bim, self.cfg, self.icp_cfg, self.spacing)


def _refined_candidates(
    with_scales: list[dict], any_yaw: bool, fit: _CandidateFit, bim_up: BimUp, sfm_up: AsBuiltUp
) -> list[dict]:
    """Each start refined (visible refit, or plain ICP for a facade start) and verified; a refinement that
    explains the photos worse than its start is undone."""
    verifier = fit.verifier
    cands: list[dict] = []
    for i, c in enumerate(with_scales):
        if sfm_up.trusted and not _up_consistent(c["T0"], bim_up, sfm_up):
            # It turns every BIM up hypothesis away from the as-built up: scored where it starts (the
            # best distinct candidates are re-fitted below whatever their kind).
            terms = verifier(c["T0"])
            cands.append(
                {
                    **c,
                    "index": i,
                    "T": c["T0"],
                    "terms": terms,
                    "score": terms["score"],
                    "refined": "none (not up-consistent)",
                }
            )
            continue
        if c["kind"] == "up_yaw" or (not any_yaw and _up_consistent(c["T0"], bim_up, sfm_up)):
            # Scale and centre from the visible BIM, then ICP on it: the extents of the whole BIM (a
            # basement, foundations) put plain ICP in the wrong basin.
            T, info = fit.refit(c["T0"])
            extra = {"refined": "visible_refit", "refit_from_start": info}
        else:  # a facade start has its scale from the plane already: a partial BIM's extents would undo it
            T, extra = _cheap_icp(fit.B, fit.N, fit.A, c["T0"], fit.icp_cfg, fit.spacing), {"refined": "icp"}
        terms, start_terms = verifier(T), verifier(c["T0"])
        if start_terms["score"] > terms["score"]:  # a refinement that explains the photos worse is undone
            T, terms, extra = c["T0"], start_terms, {"refined": f"none ({extra['refined']} verified worse)"}
        cands.append({**c, "index": i, "T": T, "terms": terms, "score": terms["score"], **extra})
    return cands


def _refit_best(cands: list[dict], B: np.ndarray, fit: _CandidateFit) -> None:
    """Re-fit the ``cfg.refit_top`` best distinct candidates on the visible BIM (kept when they verify
    better), and add each one stood on the as-built ground (in place)."""
    verifier, vcfg, ev = fit.verifier, fit.verifier.cfg, fit.verifier.evidence
    order = sorted(range(len(cands)), key=lambda i: -cands[i]["score"])
    refit_done: list[int] = []
    for i in order:
        if len(refit_done) >= fit.cfg.refit_top:
            break
        if not all(distinct(cands[i]["T"], cands[j]["T"], ev.centre, ev.scale, vcfg) for j in refit_done):
            continue
        refit_done.append(i)
        T_r, info = fit.refit(cands[i]["T"])
        terms = verifier(T_r)
        info["score_before"] = cands[i]["score"]
        info["kept"] = bool(terms["score"] > cands[i]["score"])
        if info["kept"]:
            cands[i].update({"T": T_r, "terms": terms, "score": terms["score"]})
        cands[i]["refit"] = info
    if ev.ground is not None:
        # Repeating storeys explain the depth as well one storey (or two) lower, with the unbuilt upper
        # floors then hidden underground: the best candidates also stand on the ground.
        for i in refit_done:
            T_g = grounded(B, cands[i]["T"], ev)
            if T_g is not None:
                T_g = _icp_on_built(fit.B, fit.N, fit.A, T_g, ev, verifier.bim, fit.icp_cfg, fit.spacing)
                _add_variant(cands, i, T_g, verifier(T_g), "grounded", "grounded_from")
    if fit.cfg.storey_shifts:
        _add_storey_shifts(cands, refit_done, fit)


def _add_storey_shifts(cands: list[dict], sources: list[int], fit: _CandidateFit) -> None:
    """Each re-fitted candidate a storey up and down (``storey_shifted``), added when it verifies better than
    it: the shift only opens another basin, it is no reason on its own."""
    for i in sources:
        for k, T_s in storey_shifted(fit.B, fit.N, cands[i]["T"], fit.verifier.evidence):
            terms = fit.verifier(T_s)
            if terms["score"] > cands[i]["score"]:
                refined = f"a storey {'up' if k > 0 else 'down'}"
                _add_variant(cands, i, T_s, terms, refined, "storey_shifted_from")


def _add_variant(
    cands: list[dict], i: int, T: np.ndarray, terms: dict, refined: str, source_key: str
) -> None:
    """Candidate ``i`` at another pose ``T`` appended as a candidate of its own (``source_key`` names ``i``)."""
    cands.append(
        {**cands[i], "index": len(cands), "T": T, "terms": terms, "score": terms["score"], "refined": refined}
        | {source_key: i}
    )


def _choose(
    cands: list[dict],
    B: np.ndarray,
    verifier: Verifier,
    up_known: np.ndarray | None,
    bim_up: BimUp,
    sfm_up: AsBuiltUp,
) -> tuple[int, int | None, float, dict | None]:
    """(best candidate, its runner-up among the distinct rivals, the margin, the ground tie-break record);
    marks each candidate ``distinct_from_best`` and ``rival``."""
    vcfg, ev = verifier.cfg, verifier.evidence
    best = int(max(range(len(cands)), key=lambda i: cands[i]["score"]))
    tie_break = None
    if ev.ground is not None:
        for c in cands:
            c["terms"]["below_ground"] = below_ground(B, c["T"], ev)
        best, tie_break = _ground_tie_break(cands, best, vcfg)
    # With both ups known a pose that turns the building over is not an alternative answer (the up
    # check of the confidence covers that failure); it does not count against the margin. Nor do the
    # candidates the ground broke a tie against.
    beaten = set(tie_break["beaten"]) if tie_break else set()
    rivals = [
        i
        for i in range(len(cands))
        if (up_known is None or not sfm_up.trusted or _up_consistent(cands[i]["T"], bim_up, sfm_up))
        and i not in beaten
    ]
    for c in cands:
        c["rival"] = c["index"] in rivals
    runner, margin = _runner_up(cands, best, rivals, ev, vcfg)
    return best, runner, margin, tie_break


def _runner_up(
    cands: list[dict], best: int, rivals: Sequence[int], ev: Evidence, vcfg: VerifyConfig
) -> tuple[int | None, float]:
    """(the best of ``rivals`` materially different from ``best``, ``best``'s margin over it: inf when there is
    none, negative when it scores higher); marks each candidate ``distinct_from_best``."""
    others = [i for i in rivals if distinct(cands[i]["T"], cands[best]["T"], ev.centre, ev.scale, vcfg)]
    for c in cands:
        c["distinct_from_best"] = c["index"] in others
    runner = max(others, key=lambda i: cands[i]["score"]) if others else None
    margin = cands[best]["score"] - cands[runner]["score"] if runner is not None else float("inf")
    return runner, margin


def below_ground(B: np.ndarray, T: np.ndarray, ev: Evidence) -> float:
    """Share of the BIM's surface samples ``B`` that pose ``T`` puts below the as-built ground."""
    h = sim3.apply(T, B) @ ev.ground[:3] + ev.ground[3]
    return float(np.mean(h < -ev.tol))


def grounded(B: np.ndarray, T: np.ndarray, ev: Evidence) -> np.ndarray | None:
    """``T`` moved along the as-built up so that the BIM's lowest samples sit on the ground (None when they do)."""
    lift = -float(np.percentile(sim3.apply(T, B) @ ev.ground[:3] + ev.ground[3], 1))
    if abs(lift) <= ev.tol:
        return None
    return sim3.sim3_matrix(1.0, np.eye(3), lift * ev.ground[:3]) @ T


STOREY_MIN_SHARE = 0.2
"""A floor level holds at least this share of the most populous level's upward-facing BIM surface."""
STOREY_MERGE = 0.02
"""Upward-facing surface samples closer than this fraction of the BIM's height in height are one level."""


def storey_height(B: np.ndarray, N: np.ndarray, T: np.ndarray, up: np.ndarray) -> float | None:
    """The BIM's storey height along the as-built ``up`` under pose ``T`` (SfM units), None with fewer than two
    floor levels (a single slab, a facade).

    Floor levels are the heights where much upward-facing surface lies (slab tops, and in a frame the beams'
    tops a slab's depth below them); the storey height is the spacing that most pairs of levels repeat,
    weighted by their surface: the storeys repeat, a beam's top below its slab does not add up over them.
    """
    s, R, _ = sim3.decompose_sim3(T)
    # Heights along the BIM's own level direction (the mean normal of its upward faces near the pose's
    # up): slabs are level in the BIM, while along the as-built up a pose 0.7 deg off spread each slab's
    # tops over 0.5 m of a 40 m frame, split its level and put the storey at a beam's depth (zoo 47).
    u = R.T @ up
    upward = N @ u > 0.95
    if upward.sum() < 20:
        return None
    u = N[upward].mean(0)
    u /= np.linalg.norm(u)
    h = s * (B @ u)
    H = float(np.percentile(h, 99) - np.percentile(h, 1))
    hf = np.sort(h[N @ u > 0.95])
    if H <= 0 or len(hf) < 20:
        return None
    tol = STOREY_MERGE * H
    # upward-facing samples of one slab share its height: split the sorted heights at the gaps between slabs
    groups = np.split(hf, np.flatnonzero(np.diff(hf) > tol) + 1)
    big = max(len(g) for g in groups)
    levels = [(float(np.median(g)), float(len(g))) for g in groups if len(g) >= STOREY_MIN_SHARE * big]
    if len(levels) < 2:
        return None
    lags = sorted((b[0] - a[0], a[1] * b[1]) for i, a in enumerate(levels) for b in levels[i + 1 :])
    d = np.array([x[0] for x in lags])
    w = np.array([x[1] for x in lags])
    runs = np.split(np.arange(len(d)), np.flatnonzero(np.diff(d) > tol) + 1)
    best = max(runs, key=lambda r: float(w[r].sum()))
    return float(np.average(d[best], weights=w[best]))


def storey_shifted(B: np.ndarray, N: np.ndarray, T: np.ndarray, ev: Evidence) -> list[tuple[int, np.ndarray]]:
    """``T`` moved a storey up and a storey down along the as-built up ((+1 | -1, matrix) pairs; none without
    a ground plane or storeys). Repeating storeys fit the as-built cloud as well one storey off: the cloud's
    extents put a BIM whose basement or unbuilt top floors the cloud lacks a storey off (zoo tuning site 47,
    a T-shaped frame with a basement and an unbuilt floor: chosen a storey low, the truth verifying 0.1
    better), and no ICP leaves that basin."""
    if ev.ground is None:
        return []
    up = np.asarray(ev.ground[:3], np.float64)
    h = storey_height(B, N, T, up)
    if h is None:
        return []
    return [(k, sim3.sim3_matrix(1.0, np.eye(3), k * h * up) @ T) for k in (1, -1)]


def _ground_tie_break(cands: list[dict], best: int, vcfg: VerifyConfig) -> tuple[int, dict]:
    """Among the candidates within ``vcfg.ground_tie`` of the best score, the one that puts clearly less of
    the BIM below the ground (by more than ``vcfg.underground_margin``). The depth cannot see underground,
    so a BIM turned over, or sunk by a storey, hides its unbuilt upper floors there instead of showing them
    in free space; buildings rise from the ground. A basement is no such tie: moved up it stands in free space.

    Returns the choice and ``{"beaten": [...]}``: the near-equal candidates that put clearly more underground
    than it (no rivals for the margin), with the details when the ground changed the choice.
    """
    if cands[best]["score"] < vcfg.min_score:
        return best, {"beaten": []}  # no pose explains the photos: nothing to break a tie between
    near = [
        i
        for i in range(len(cands))
        if cands[i]["score"] >= max(cands[best]["score"] - vcfg.ground_tie, vcfg.min_score)
    ]
    low = min(near, key=lambda i: (cands[i]["terms"]["below_ground"], -cands[i]["score"]))
    choice = (
        low
        if cands[best]["terms"]["below_ground"] - cands[low]["terms"]["below_ground"]
        > vcfg.underground_margin
        else best
    )
    lim = cands[choice]["terms"]["below_ground"] + vcfg.underground_margin
    out: dict = {"beaten": [i for i in near if cands[i]["terms"]["below_ground"] > lim]}
    if choice != best:
        out.update(
            {
                "chosen": int(choice),
                "instead_of": int(best),
                "score_given_up": float(cands[best]["score"] - cands[choice]["score"]),
                "below_ground": [
                    float(cands[choice]["terms"]["below_ground"]),
                    float(cands[best]["terms"]["below_ground"]),
                ],
            }
        )
    return int(choice), out


def make_verifier(
    run: RunFolder,
    cameras: dict,
    vertices: np.ndarray,
    faces: np.ndarray,
    building: np.ndarray,
    ground_plane: list[float] | None,
    cfg: InitConfig,
    seed: int = 0,
) -> Verifier:
    """The verification of a run folder's poses (what the init stage scored by, and every later stage)."""
    from bim_align.align.verify import evidence_from_run

    ev = evidence_from_run(run, cameras, building, ground_plane, cfg.verify)
    return verifier_from_evidence(ev, vertices, faces, building, cfg, seed)


def verifier_from_evidence(
    ev: Evidence,
    vertices: np.ndarray,
    faces: np.ndarray,
    building: np.ndarray,
    cfg: InitConfig,
    seed: int = 0,
) -> Verifier:
    """A ``Verifier`` on ``ev`` whose footprint term uses the init stage's samples of the BIM and the cloud."""
    B = voxel_thin(sample_surface(vertices, faces, cfg.n_samples, seed=seed)[0], cfg.uniform_cells)
    A = np.asarray(building, np.float64)
    if len(A) > cfg.n_samples:
        A = A[np.random.default_rng(seed).choice(len(A), cfg.n_samples, replace=False)]
    A = voxel_thin(A, cfg.uniform_cells)
    _, E_a = principal_frame(A)
    return Verifier(ev, BimDepth(vertices, faces), cfg.verify, lambda T: pose_footprint(B, A, E_a, T, cfg))


def candidate_id(c: dict) -> int:
    """A candidate's number in ``alignment.json``: the pca24 keep their cube index 0-23; the up-consistent
    candidates are numbered after them."""
    return int(c["rotation_index"] if c["kind"] == "pca24" and "grounded_from" not in c else 24 + c["index"])


def _candidate_record(c: dict, chosen: bool) -> InitCandidate:
    extra = {
        k: c[k]
        for k in ("up_hypothesis", "yaw_deg", "peak", "turn_deg", "plane", "front", "refit", "grounded_from")
        if k in c
    }
    return InitCandidate(
        rotation_index=candidate_id(c),
        score=float(c["score"]),
        kind=c["kind"],
        footprint_score=float(3.0 * c["terms"]["footprint"]),
        footprint_start=float(c["footprint_start"]),
        scale_factor=float(c["scale_factor"]),
        terms={k: round(float(v), 5) for k, v in c["terms"].items()},
        distinct_from_chosen=bool(c["distinct_from_best"]),
        rival=bool(c["rival"]),
        refined=c["refined"],
        matrix=c["T"].tolist(),
        start_matrix=c["T0"].tolist(),
        chosen=chosen,
        **extra,
    )


def tied_candidates(
    cands: Sequence[Mapping[str, Any]],
    best: int,
    centre: np.ndarray,
    scale: float,
    vcfg: VerifyConfig,
    top: int,
) -> list[int]:
    """The chosen candidate ``best`` and its rivals (``"rival"``) that score within ``vcfg.min_margin`` of it,
    each materially different from the others (``distinct`` on ``"T"``), best first, at most ``top``."""
    floor = cands[best]["score"] - vcfg.min_margin
    picked = [best]
    for i in sorted(range(len(cands)), key=lambda i: -cands[i]["score"]):
        if len(picked) >= top or cands[i]["score"] < floor:
            break
        if cands[i].get("rival") and all(
            distinct(np.asarray(cands[i]["T"]), np.asarray(cands[j]["T"]), centre, scale, vcfg)
            for j in picked
        ):
            picked.append(i)
    return picked


def rechoose(vi: VerifiedInit, best: int, verifier: Verifier) -> VerifiedInit:
    """``vi`` with ``best`` chosen instead: its runner-up and margin (possibly negative: the verification
    preferred another) among the rivals materially different from it."""
    cands = vi.candidates
    rivals = [i for i, c in enumerate(cands) if c.get("rival")]
    runner, margin = _runner_up(cands, best, rivals, verifier.evidence, verifier.cfg)
    return VerifiedInit(cands[best]["T"], best, cands, margin, runner, vi.info)


def _edge_tie(
    vi: VerifiedInit,
    verifier: Verifier,
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: dict,
    survey: SurveyArtifact | None,
    cfg: InitConfig,
    notes: list[str],
) -> tuple[VerifiedInit, dict | None]:
    """The edge tie-break (``align/edge_tie.py``) where the verification's margin is a near tie."""
    if not cfg.edge_tie_break or survey is None or not np.isfinite(vi.margin):
        return vi, None
    if vi.margin >= verifier.cfg.min_margin:
        return vi, None
    ev = verifier.evidence
    tied = tied_candidates(vi.candidates, vi.best, ev.centre, ev.scale, verifier.cfg, cfg.edge_tie_top)
    if len(tied) < 2:
        return vi, None
    from bim_align.align.edge_tie import TIE_FIT, edge_tie_break, tie_views

    ecfg = TIE_FIT
    views = tie_views(
        cameras, survey.image_dir, cfg.edge_tie_views, cfg.edge_tie_long_side, ecfg.blur_sigma_px
    )
    if not views:
        return vi, {"skipped": f"no registered photo found in {survey.image_dir}"}
    rec = edge_tie_break(
        vertices,
        faces,
        [(i, vi.candidates[i]["T"]) for i in tied],
        views,
        ecfg,
        cfg.edge_tie_min_gain,
    )
    chosen, was = rec["chosen"], vi.best
    for row in rec["candidates"]:
        row["candidate"] = candidate_id(vi.candidates[row.pop("index")])
    rec["chosen"] = candidate_id(vi.candidates[chosen])
    if rec["changed"]:
        notes.append(
            f"the verification could not tell {len(tied)} poses apart (margin {vi.margin:.3f}); the BIM's edges "
            f"in the photos chose candidate {rec['chosen']} (edge cost {100 * rec['gain']:.1f}% below the "
            f"next) over its choice, candidate {candidate_id(vi.candidates[was])}: check the overlays"
        )
        vi = rechoose(vi, chosen, verifier)
    return vi, rec


def run_initial(
    bim: BimArtifact,
    building: BuildingCloudArtifact,
    recon: ReconstructionArtifact | None,
    cfg: InitConfig,
    run: RunFolder,
    seed: int = 0,
    survey: SurveyArtifact | None = None,
) -> AlignmentArtifact:
    """Stage "init": writes ``alignment.json`` with the chosen matrix, every scored candidate and the
    confidence of the choice (``init_search`` says how it was made). With the ``survey`` (its photos), a
    near tie is broken by the BIM's edges in the photos (``init.edge_tie_break``)."""
    from bim_align.align.alignment_file import write_alignment
    from bim_align.align.confidence import assess, edges_prefer_rival, up_cosine, up_disagreement
    from bim_align.align.up_axis import asbuilt_up, infer_bim_up
    from bim_align.io.bim import read_bim
    from bim_align.io.colmap import read_sparse_model

    t0 = time.perf_counter()
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    mesh = read_bim(bim)
    A = _read_points(building)
    if len(A) > cfg.n_samples:
        A = A[np.random.default_rng(seed).choice(len(A), cfg.n_samples, replace=False)]
    is_ifc = any(str(src).lower().endswith((".ifc", ".ifczip")) for src in bim.sources)
    bim_up = infer_bim_up(
        mesh.vertices,
        mesh.faces,
        mesh.up_axis,
        "IFC" if is_ifc else "bim.up_axis, site.json or the glTF convention",
    )
    cameras = {}
    sfm_dir = recon.path("images").parent if recon is not None and "images" in recon.files else run.sfm_dir
    if (sfm_dir / "images.bin").is_file() or (sfm_dir / "images.txt").is_file():
        cameras = read_sparse_model(sfm_dir).cameras
    rots = np.array([c.R for c in cameras.values()]).reshape(-1, 3, 3)
    sfm_up = asbuilt_up(rots, building.ground_plane) if cfg.use_up_prior else AsBuiltUp(None, "off")
    search: dict = {"bim_up": bim_up.to_json(), "asbuilt_up": sfm_up.to_json(), "up_source": sfm_up.source}
    notes = up_disagreement(search)
    search.update(
        {"init_config": cfg.model_dump(mode="json"), "seed": seed, "ground_plane": building.ground_plane}
    )
    if cfg.verified and cameras:
        verifier = make_verifier(
            run, cameras, mesh.vertices, mesh.faces, _read_points(building), building.ground_plane, cfg, seed
        )
        vi = verified_initial_alignment(
            mesh.vertices, mesh.faces, A, verifier, cfg, bim_up, sfm_up, seed=seed
        )
        tie_notes: list[str] = []
        vi, tie = _edge_tie(vi, verifier, mesh.vertices, mesh.faces, cameras, survey, cfg, tie_notes)
        T, best = vi.T, vi.candidates[vi.best]
        scale = sim3.decompose_sim3(T)[0]
        cands = [_candidate_record(c, i == vi.best) for i, c in enumerate(vi.candidates)]
        up_cos = up_cosine(T, search)
        # the margin's comparison view by view: a near tie every view agrees on is no coin toss
        views = (
            verifier.consistency(T, vi.candidates[vi.runner_up]["T"]) if vi.runner_up is not None else None
        )
        conf = assess(
            best["terms"],
            cfg.verify,
            vi.margin,
            up_cos,
            notes + tie_notes,
            ["up_disagreement"] * len(notes) + ["edge_tie_break"] * len(tie_notes),
            views,
            edges_prefer_rival(tie),
        )
        conf["margin_source"] = "init"
        search.update(
            {
                "method": "verified",
                "chosen": cands[vi.best].rotation_index,
                "kind": best["kind"],
                "score": best["score"],
                "margin": conf["margin"],
                **({"margin_views": views} if views is not None else {}),
                "runner_up": cands[vi.runner_up].rotation_index if vi.runner_up is not None else None,
                **{k: best[k] for k in ("yaw_deg", "up_hypothesis") if k in best},
                **vi.info,
            }
        )
        if up_cos is not None:
            search["up_cos"] = up_cos
        if tie is not None:
            search["edge_tie_break"] = tie
        method = "verified"
    else:
        # Without cameras (or switched off) the paper's footprint choice, with the up-constrained yaw search.
        up_b = bim_up.hypotheses[0] if bim_up.sign_settled else None
        res = initial_alignment(_sample_bim(mesh, cfg, seed), A, cfg, up_b, sfm_up.up, up_yaw=sfm_up.trusted)
        T, scale = res.T, res.scale
        cands = [
            InitCandidate(
                rotation_index=c["rotation_index"],
                score=c["score"],
                ious=c["ious"],
                kind="pca24",
                **({"up_cos": c["up_cos"]} if "up_cos" in c else {}),
                matrix=c["T"].tolist(),
                chosen=res.method == "pca24" and i == res.best_index,
            )
            for i, c in enumerate(res.candidates)
        ]
        search.update(
            {
                "method": res.method,
                "best_candidate": int(res.candidates[res.best_index]["rotation_index"]),
                **{k: v for k, v in res.search.items() if k != "T"},
            }
        )
        if res.method == "up_yaw":
            search["rotation_to_best_candidate_deg"] = sim3.rotation_angle_deg(
                res.T, res.candidates[res.best_index]["T"]
            )
        if not cameras:
            notes.append("no registered cameras: the pose could not be verified against the photos")
        conf = {
            "level": "low",
            "score": None,
            "margin": None,
            "terms": {},
            "reasons": notes or ["verification against the photos is switched off (init.verified)"],
        }
        method = res.method
    Tl = T.tolist()
    art = AlignmentArtifact(
        run_dir=str(run.root),
        bim_to_sfm=Tl,
        stages={"init": Tl},
        scale=scale,
        units={"bim": bim.units, "alpha_cm_per_bim_unit": bim.alpha_cm_per_bim_unit},
        init_candidates=cands,
        init_search=search,
    )
    art.history["init"] = {"seed": seed, "up_source": sfm_up.source}
    art.summary = {
        "method": method,
        "rotation_index": search.get("chosen", search.get("best_candidate")),
        "score": conf["score"],
        "scale": scale,
        "up_source": sfm_up.source,
        "bim_up": bim_up.axis,
        "bim_up_method": bim_up.method,
        "confidence": conf["level"],
        "stages_confidence": {"init": conf},
    }
    write_alignment(run, art, "init", fresh=True)
    art.add_file("alignment", run.alignment_json)
    art.wall_s = time.perf_counter() - t0
    return art


def _sample_bim(mesh, cfg: InitConfig, seed: int) -> np.ndarray:
    return sample_surface(mesh.vertices, mesh.faces, cfg.n_samples, seed=seed)[0]
