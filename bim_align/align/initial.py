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
from dataclasses import dataclass, field
from itertools import permutations, product
from pathlib import Path

import numpy as np

from bim_align.align import sim3
from bim_align.align.config import InitConfig
from bim_align.align.sampling import sample_surface
from bim_align.artifacts import (
    AlignmentArtifact,
    BimArtifact,
    BuildingCloudArtifact,
    InitCandidate,
    ReconstructionArtifact,
)
from bim_align.errors import InputError
from bim_align.run_folder import RunFolder, write_json_atomic

TRUSTED_UP_SOURCES = ("ground_plane", "camera_image_up")
"""Up directions measured from the reconstruction, good enough to constrain the rotation."""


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


def footprint_ious(A: np.ndarray, B: np.ndarray, resolution: int, closing: int = 1) -> np.ndarray:
    """IoUs of the XY, XZ and YZ binary footprints of two point sets given in the same frame."""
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
    for ax in ((0, 1), (0, 2), (1, 2)):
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


def initial_alignment(bim_points: np.ndarray, asbuilt_points: np.ndarray, cfg: InitConfig,
                      up_bim: np.ndarray | None = None, up_sfm: np.ndarray | None = None,
                      up_yaw: bool = True) -> InitResult:
    """The paper's initial alignment on two point sets (pure). Up vectors are optional (the prior);
    with both given, ``cfg.up_yaw_search`` and ``up_yaw`` (the caller's trust in ``up_sfm``), the
    up-constrained yaw search chooses the matrix."""
    B = np.asarray(bim_points, dtype=np.float64)
    A = np.asarray(asbuilt_points, dtype=np.float64)
    if len(B) < 10 or len(A) < 10:
        raise InputError(f"initial alignment needs at least 10 points on each side (BIM {len(B)}, as-built {len(A)})")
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
        cands.append({"rotation_index": k, "score": float(ious.sum()), "ious": [float(x) for x in ious],
                      "T": sim3.sim3_matrix(s, R, t)})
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
    info = {"scale": s, "extent_bim": ext_b.tolist(), "extent_asbuilt": ext_a.tolist(),
            "eigen_ratio_asbuilt": _eigen_ratios(A), "eigen_ratio_bim": _eigen_ratios(B),
            "best_by_score": best, "up_prior": bool(use_prior)}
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


def up_yaw_search(B: np.ndarray, A: np.ndarray, s0: float, up_bim: np.ndarray, up_sfm: np.ndarray,
                  cfg: InitConfig) -> dict:
    """Rotation constrained to map ``up_bim`` onto ``up_sfm``; the yaw about it maximises the footprint score.

    Footprints are taken in the as-built gravity frame (plan = XY, elevations = XZ and YZ). After
    the yaw is found the scale is re-estimated from both clouds' percentile extents along the same
    (gravity-frame) axes, which is far less biased than comparing extents along each cloud's own
    principal axes, and the yaw is refined at that scale.
    """
    pct = cfg.extent_percentile
    Fa = gravity_frame(up_sfm, A)
    Fb = gravity_frame(up_bim, B)
    Qa = A @ Fa
    ca = _box_centre(Qa, pct)
    Bf = B @ Fb  # BIM in its own gravity frame: a yaw about z maps it into the as-built's

    def evaluate(yaw: float, s: float) -> tuple[float, np.ndarray, np.ndarray]:
        Qb = s * (Bf @ _axis_rotation(2, yaw).T)
        t = ca - _box_centre(Qb, pct)
        ious = footprint_ious(Qa, Qb + t, cfg.footprint_resolution, cfg.footprint_closing)
        return float(ious.sum()), ious, t

    def climb(yaw: float, s: float, steps: list[float]) -> tuple[float, float]:
        best = evaluate(yaw, s)[0]
        for step in steps:
            improved = True
            while improved:
                improved = False
                for sign in (1.0, -1.0):
                    sc = evaluate(yaw + sign * step, s)[0]
                    if sc > best + 1e-9:
                        best, yaw, improved = sc, yaw + sign * step, True
        return best, yaw

    step = max(float(cfg.yaw_step_deg), 0.1)
    sweep = [(evaluate(y, s0)[0], float(y)) for y in np.arange(0.0, 360.0, step)]
    sweep.sort(reverse=True)
    fine_steps = [d for d in cfg.refine_steps_deg if d < step] or [step / 4]
    score, yaw = max(climb(y, s0, fine_steps) for _, y in sweep[: max(1, cfg.refine_top)])
    # Scale from extents along common axes (the BIM turned into the as-built gravity frame).
    Qb = Bf @ _axis_rotation(2, yaw).T
    ext_a = np.percentile(Qa, 100 - pct, 0) - np.percentile(Qa, pct, 0)
    ext_b = np.percentile(Qb, 100 - pct, 0) - np.percentile(Qb, pct, 0)
    s = float(np.linalg.norm(ext_a) / np.linalg.norm(ext_b))
    score, yaw = climb(yaw, s, fine_steps[-2:])
    _, ious, t = evaluate(yaw, s)
    R = Fa @ _axis_rotation(2, yaw) @ Fb.T
    return {"yaw_deg": float(yaw % 360.0), "score": score, "ious": [float(x) for x in ious], "scale": s,
            "scale_pca": s0, "sweep_best": [[round(sc, 4), y] for sc, y in sweep[:5]],
            "T": sim3.sim3_matrix(s, R, Fa @ t)}


def _axis_rotation(axis: int, deg: float) -> np.ndarray:
    c, sn = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    M = np.eye(3)
    M[i, i] = M[j, j] = c
    M[i, j], M[j, i] = -sn, sn
    return M


def _refine_candidate(c: dict, B: np.ndarray, Qa: np.ndarray, E_a: np.ndarray, ca: np.ndarray, s: float,
                      cfg: InitConfig) -> dict:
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
    out.update({"score": best, "ious": [float(x) for x in ious], "T": sim3.sim3_matrix(s, R, E_a @ t_pf),
                "score_pca": score0, "refined_deg": sim3.rotation_angle_deg(R, R0)})
    return out


def _eigen_ratios(P: np.ndarray) -> list[float]:
    """sigma2/sigma1 and sigma3/sigma2: near 1 means PCA directions are ill-defined in that plane."""
    w = np.sort(np.linalg.eigvalsh(np.cov((P - P.mean(0)).T)))[::-1]
    return [float(np.sqrt(w[1] / w[0])), float(np.sqrt(w[2] / max(w[1], 1e-300)))]


def sfm_up_direction(centres: np.ndarray, rotations: np.ndarray, building_points: np.ndarray,
                     ground_plane: list[float] | None) -> tuple[np.ndarray, str]:
    """The reconstruction's up vector and where it came from."""
    if ground_plane is not None:
        n = np.asarray(ground_plane[:3], dtype=np.float64)
        return n / np.linalg.norm(n), "ground_plane"
    if len(rotations):
        # Photos are taken roughly upright: the image -y axes agree on "up"; horizontal parts cancel.
        up = -rotations[:, 1, :].mean(0)
        if np.linalg.norm(up) > 0.5:
            return up / np.linalg.norm(up), "camera_image_up"
    d = centres.mean(0) - building_points.mean(0)
    return d / np.linalg.norm(d), "building_to_cameras"


def _read_points(building: BuildingCloudArtifact) -> np.ndarray:
    import open3d as o3d

    path = building.path("building") if "building" in building.files else next(iter(building.files.values())).resolve(building.run_dir)
    pc = o3d.io.read_point_cloud(str(path))
    P = np.asarray(pc.points, dtype=np.float64)
    if len(P) == 0:
        raise InputError(f"{path}: the building cloud is empty; check the building extraction stage")
    return P


def _write_alignment(run: RunFolder, art: AlignmentArtifact) -> None:
    """alignment.json in the ARCHITECTURE format (other stages' entries are kept)."""
    doc = {"bim_to_sfm": art.bim_to_sfm, "stages": art.stages, "scale": art.scale, "units": art.units,
           "init_candidates": [c.model_dump() for c in art.init_candidates], "init_search": art.init_search}
    write_json_atomic(run.alignment_json, doc)


def run_initial(bim: BimArtifact, building: BuildingCloudArtifact, recon: ReconstructionArtifact | None,
                cfg: InitConfig, run: RunFolder, seed: int = 0) -> AlignmentArtifact:
    """Stage "init": writes ``alignment.json`` with the chosen matrix and all 24 scored candidates."""
    from bim_align.io.bim import axis_vector, read_bim

    t0 = time.perf_counter()
    mesh = read_bim(bim)
    Bp, _, _ = sample_surface(mesh.vertices, mesh.faces, cfg.n_samples, seed=seed)
    A = _read_points(building)
    if len(A) > cfg.n_samples:
        A = A[np.random.default_rng(seed).choice(len(A), cfg.n_samples, replace=False)]

    up_bim = axis_vector(mesh.up_axis) if mesh.up_axis else None
    up_sfm, up_source = None, "off"
    if cfg.use_up_prior:
        centres = rots = np.zeros((0, 3))
        if recon is not None and "images" in recon.files:
            from bim_align.io.colmap import read_sparse_model

            model = read_sparse_model(recon.path("images").parent)
            centres = np.array([c.center for c in model.cameras.values()]).reshape(-1, 3)
            rots = np.array([c.R for c in model.cameras.values()]).reshape(-1, 3, 3)
        if len(centres) or building.ground_plane is not None:
            up_sfm, up_source = sfm_up_direction(centres, rots, A, building.ground_plane)
        else:
            up_source = "no cameras or ground plane"
        if up_bim is None:
            up_source = "BIM up axis unknown (set bim.up_axis)"
    # The yaw search trusts the up direction only when it was measured (ground plane, image-up).
    res = initial_alignment(Bp, A, cfg, up_bim, up_sfm, up_yaw=up_source in TRUSTED_UP_SOURCES)
    T = res.T.tolist()
    cands = [InitCandidate(rotation_index=c["rotation_index"], score=c["score"], ious=c["ious"],
                           **({"up_cos": c["up_cos"]} if "up_cos" in c else {}), matrix=c["T"].tolist(),
                           chosen=res.method == "pca24" and i == res.best_index)
             for i, c in enumerate(res.candidates)]
    search = {"method": res.method, "best_candidate": int(res.candidates[res.best_index]["rotation_index"])}
    if res.method == "up_yaw":
        search.update({k: v for k, v in res.search.items() if k != "T"})
        search["up_source"] = up_source
        search["rotation_to_best_candidate_deg"] = sim3.rotation_angle_deg(
            sim3.decompose_sim3(res.T)[1], sim3.decompose_sim3(res.candidates[res.best_index]["T"])[1])
    art = AlignmentArtifact(run_dir=str(run.root), bim_to_sfm=T, stages={"init": T}, scale=res.scale,
                            units={"bim": bim.units, "alpha_cm_per_bim_unit": bim.alpha_cm_per_bim_unit},
                            init_candidates=cands, init_search=search)
    art.history["init"] = {**res.info, "up_source": up_source, "seed": seed}
    _write_alignment(run, art)
    art.add_file("alignment", run.alignment_json)
    art.summary = {"method": res.method, "rotation_index": res.candidates[res.best_index]["rotation_index"],
                   "score": res.search.get("score", res.candidates[res.best_index]["score"]), "scale": res.scale,
                   "up_source": up_source, "tied": res.info.get("tied", [])}
    if res.method == "up_yaw":
        art.summary["yaw_deg"] = res.search["yaw_deg"]
    art.wall_s = time.perf_counter() - t0
    return art


def read_alignment(path: str | Path) -> dict:
    """alignment.json as a dict with numpy matrices under ``bim_to_sfm`` and ``stages``."""
    import json

    d = json.loads(Path(path).read_text())
    d["bim_to_sfm"] = np.asarray(d["bim_to_sfm"], dtype=np.float64)
    d["stages"] = {k: np.asarray(v, dtype=np.float64) for k, v in d.get("stages", {}).items()}
    return d
