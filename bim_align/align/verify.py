"""Does a BIM pose explain what the cameras saw? Depth, free space, facing and silhouette terms.

The evidence is a few registered views (``cfg.views``, spread over the camera centres) at a low
resolution (``cfg.width`` pixels across): per pixel the observed range along its ray (the dense
stage's depth maps, block medians; else the dense cloud z-buffered into the view) and whether the
building cloud covers the pixel. A candidate pose ``T`` (BIM -> SfM similarity) is scored by ray
casting the BIM mesh (open3d ``RaycastingScene``; the rays are moved into the BIM frame, so one
scene serves every candidate) and comparing, with the tolerance ``cfg.depth_tolerance`` times the
as-built building's diagonal:

* ``support``: pixels where the BIM's first surface lies at the observed range, over the pixels
  that show the building or the visible BIM (an IoU of agreeing depth); ``support_fine`` the same
  within ``cfg.fine_tolerance`` (a facade's relief; MVS noise keeps it small for every pose);
* ``violation``: of the BIM pixels with an observed range, those where the BIM lies in front of
  it, i.e. in space the camera saw through;
* ``front``: of the visible BIM pixels, those whose surface faces the camera (a facade seen from
  behind, or a model turned inside out, shows its back);
* ``silhouette``: IoU of the visible BIM (not behind an observed surface) with the building pixels;
* ``footprint``: the paper's XY/XZ/YZ footprint score over 3, when the caller has it;
* ``occluded`` (not in the score): of the BIM pixels with an observed range, those where something lies
  in front of the BIM (a scaffold, a crane, a container; or the pose is off): clutter the photometric
  stages see inside the BIM's silhouette.

``score = w_support support + w_fine support_fine + w_silhouette silhouette + w_footprint footprint
          - w_violation violation - w_back (1 - front)`` (weights in ``VerifyConfig``).

``view_consistency`` compares two poses view by view: whether a small margin between them is one
that every view agrees on (a near-symmetric building whose few asymmetric parts decide) or a coin toss.

``visible_samples`` is the other use of the same evidence: which BIM surface samples some camera
can see under a pose (above the as-built ground, inside a frustum, facing that camera, neither
hidden by the BIM itself nor behind an observed surface). Floors not built yet are not left out
there: under a pose still far off, "above the as-built top" says nothing about being unbuilt.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bim_align.align import sim3
from bim_align.align.config import VerifyConfig
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.run_folder import RunFolder

TERMS = ("support", "violation", "front", "silhouette", "footprint")


@dataclass
class TopMap:
    """Height above the ground of the as-built building's top, per ground-plane cell (max over its points;
    empty cells take their neighbours' max); -inf off the building."""

    ground: np.ndarray
    axes: np.ndarray
    """[2,3] orthonormal in-plane axes."""
    origin: np.ndarray
    """[2] in-plane coordinates of cell (0, 0)'s corner."""
    cell: float
    grid: np.ndarray

    @classmethod
    def of(cls, points: np.ndarray, ground: np.ndarray, cell: float) -> TopMap:
        n = ground[:3]
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        axes = np.stack([a, np.cross(n, a)])
        uv = points @ axes.T
        h = points @ n + ground[3]
        origin = uv.min(0) - cell
        ij = np.floor((uv - origin) / cell).astype(np.int64)
        grid = np.full(tuple(ij.max(0) + 2), -np.inf)
        np.maximum.at(grid, (ij[:, 0], ij[:, 1]), h)
        # fill the cells between points (MVS holes) from their neighbours, without raising measured ones
        filled = cv2.dilate(
            np.where(np.isfinite(grid), grid, -1e30).astype(np.float32), np.ones((3, 3), np.uint8)
        )
        grid = np.where(np.isfinite(grid), grid, np.where(filled < -1e29, -np.inf, filled))
        return cls(ground, axes, origin, float(cell), grid.astype(np.float64))

    def at(self, P: np.ndarray) -> np.ndarray:
        """The top above each point's ground position (-inf off the building)."""
        ij = np.floor((P @ self.axes.T - self.origin) / self.cell).astype(np.int64)
        ok = (ij >= 0).all(1) & (ij[:, 0] < self.grid.shape[0]) & (ij[:, 1] < self.grid.shape[1])
        out = np.full(len(P), -np.inf)
        out[ok] = self.grid[ij[ok, 0], ij[ok, 1]]
        return out

    def above(self, P: np.ndarray, tol: float) -> np.ndarray:
        """Points higher than the as-built top under them by more than ``tol``, over the building."""
        top = self.at(P)
        return np.isfinite(top) & (P @ self.ground[:3] + self.ground[3] > top + tol)


@dataclass
class Evidence:
    """What the selected views observed, flattened over their pixels (SfM frame)."""

    cameras: list[Camera]
    """The selected views at verification resolution (pinhole)."""
    origins: np.ndarray
    """[N,3] ray origins (camera centres)."""
    dirs: np.ndarray
    """[N,3] unit ray directions."""
    observed: np.ndarray
    """[N] observed range along the ray (0: nothing measured)."""
    building: np.ndarray
    """[N] bool: the building cloud covers the pixel."""
    view: np.ndarray
    """[N] index into ``cameras``."""
    scale: float
    """Diagonal of the as-built building cloud (the unit of every tolerance)."""
    tol: float
    """Depth agreement tolerance (SfM units)."""
    ground: np.ndarray | None = None
    """Ground plane (a, b, c, d), unit normal towards the cameras."""
    source: str = ""
    """Where the observed ranges came from."""
    centre: np.ndarray = field(default_factory=lambda: np.zeros(3))
    """Centre of the as-built building cloud (where two poses are compared)."""
    top: TopMap | None = None
    """The as-built building's top, cell by cell over the ground (when the ground is known)."""
    info: dict[str, Any] = field(default_factory=dict)


def select_views(cameras: Mapping[str, Camera], n: int) -> list[str]:
    """``n`` view names spread over the camera centres (farthest-point order from the first name)."""
    names = sorted(cameras)
    if n <= 0 or n >= len(names):
        return names
    C = np.array([cameras[k].center for k in names])
    picked = [0]
    d = np.linalg.norm(C - C[0], axis=1)
    while len(picked) < n:
        i = int(np.argmax(d))
        picked.append(i)
        d = np.minimum(d, np.linalg.norm(C - C[i], axis=1))
    return [names[i] for i in sorted(picked)]


def _low_res(cam: Camera, width: int) -> Camera:
    pin = Camera(cam.name, cam.K.copy(), cam.cam_from_world.copy(), cam.width, cam.height)
    return pin.scaled(min(1.0, width / cam.width))


def _pixel_rays(cam: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(origins, unit directions, camera-frame z of each direction) through every pixel centre."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
    return o, d, d @ cam.R[2]


def block_depth(z: np.ndarray, width: int, height: int) -> np.ndarray:
    """A z-depth map (0 invalid) reduced to ``width`` x ``height``: the median of each block's valid values."""
    z = np.asarray(z, np.float32)
    z = np.where(np.isfinite(z) & (z > 0), z, np.nan).astype(np.float32)
    kx, ky = max(1, z.shape[1] // width), max(1, z.shape[0] // height)
    z = cv2.resize(z, (width * kx, height * ky), interpolation=cv2.INTER_NEAREST)
    blocks = z.reshape(height, ky, width, kx).transpose(0, 2, 1, 3).reshape(height, width, -1)
    valid = np.isfinite(blocks)
    out = np.zeros((height, width), np.float32)
    enough = valid.sum(-1) >= max(1, valid.shape[-1] // 4)  # a block mostly in a hole stays unmeasured
    with warnings.catch_warnings():  # all-hole blocks: NaN, dropped just below
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(np.where(valid, blocks, np.nan), axis=-1)
    out[enough] = med[enough]
    return out


def zbuffer(points: np.ndarray, cam: Camera) -> np.ndarray:
    """Nearest z-depth of ``points`` per pixel of ``cam`` (0 where none projects)."""
    uv, z = cam.project(points)
    u = np.floor(uv[:, 0]).astype(np.int64)
    v = np.floor(uv[:, 1]).astype(np.int64)
    ok = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
    out = np.full(cam.width * cam.height, np.inf)
    np.minimum.at(out, v[ok] * cam.width + u[ok], z[ok])
    out[~np.isfinite(out)] = 0.0
    return out.reshape(cam.height, cam.width)


def build_evidence(
    cameras: Mapping[str, Camera],
    building_points: np.ndarray,
    cfg: VerifyConfig,
    depth_maps: Mapping[str, np.ndarray] | None = None,
    scene_points: np.ndarray | None = None,
    ground_plane: list[float] | np.ndarray | None = None,
) -> Evidence:
    """The evidence of ``cfg.views`` views: observed ranges from ``depth_maps`` (z-depth per image name at
    any resolution, 0 invalid), else from ``scene_points`` (the dense cloud) or ``building_points``
    z-buffered; building pixels from ``building_points`` that lie at the observed depth."""
    A = np.asarray(building_points, np.float64)
    if len(A) < 10:
        raise InputError(
            f"verification needs the building cloud (it has {len(A)} points); check the building stage"
        )
    if not cameras:
        raise InputError("verification needs registered cameras; check the SfM stage")
    scale = float(np.linalg.norm(np.percentile(A, 99, 0) - np.percentile(A, 1, 0)))
    tol = cfg.depth_tolerance * scale
    with_maps = [n for n in cameras if depth_maps is not None and n in depth_maps]
    pool = {n: cameras[n] for n in with_maps} if len(with_maps) >= min(3, len(cameras)) else dict(cameras)
    names = select_views(pool, cfg.views)
    cams, O, D, R, Bm, Vi = [], [], [], [], [], []
    n_map = 0
    for i, name in enumerate(names):
        cam = _low_res(cameras[name], cfg.width)
        o, d, dz = _pixel_rays(cam)
        if depth_maps is not None and name in depth_maps:
            z = block_depth(depth_maps[name], cam.width, cam.height)
            n_map += 1
        else:
            z = zbuffer(scene_points if scene_points is not None else A, cam)
        z = z.ravel().astype(np.float64)
        rng_obs = np.where(z > 0, z / np.maximum(dz, 1e-9), 0.0)
        # Building pixels: a building point projects there and is not hidden behind the observed surface.
        zb = zbuffer(A, cam).ravel()
        bmask = (zb > 0) & ((z <= 0) | (zb <= z + tol * dz))
        bmask = (
            cv2.morphologyEx(
                bmask.reshape(cam.height, cam.width).astype(np.uint8),
                cv2.MORPH_CLOSE,
                np.ones((3, 3), np.uint8),
            )
            .ravel()
            .astype(bool)
        )
        cams.append(cam)
        O.append(o)
        D.append(d)
        R.append(rng_obs)
        Bm.append(bmask)
        Vi.append(np.full(len(d), i))
    source = (
        "dense depth maps"
        if n_map == len(names)
        else f"dense depth maps ({n_map} views), projected cloud ({len(names) - n_map})"
        if n_map
        else "projected dense cloud"
        if scene_points is not None
        else "projected building cloud"
    )
    g = None if ground_plane is None else np.asarray(ground_plane, np.float64)
    top = None if g is None else TopMap.of(A, g, 2.0 * tol)
    centre = 0.5 * (np.percentile(A, 99, 0) + np.percentile(A, 1, 0))
    info = {
        "views": names,
        "pixels": int(sum(len(x) for x in R)),
        "observed_fraction": float(np.mean(np.concatenate(R) > 0)),
    }
    return Evidence(
        cams,
        np.vstack(O),
        np.vstack(D),
        np.concatenate(R),
        np.concatenate(Bm),
        np.concatenate(Vi),
        scale,
        tol,
        g,
        source,
        centre,
        top,
        info,
    )


def evidence_from_run(
    run: RunFolder,
    cameras: Mapping[str, Camera],
    building_points: np.ndarray,
    ground_plane: list[float] | np.ndarray | None,
    cfg: VerifyConfig,
) -> Evidence:
    """The evidence of a run folder: the dense stage's depth maps (``dense/depth/<stem>.npy``) of the
    selected views, else the dense cloud (``dense/dense.ply``) z-buffered into them."""
    depth_dir = run.dense_dir / "depth"
    with_maps = {n: c for n, c in cameras.items() if (depth_dir / f"{Path(n).stem}.npy").is_file()}
    maps: dict[str, np.ndarray] = {}
    scene = None
    if len(with_maps) >= min(3, len(cameras)):
        for name in select_views(with_maps, cfg.views):
            maps[name] = np.load(depth_dir / f"{Path(name).stem}.npy")
    elif run.dense_ply.is_file():
        from bim_align.reconstruct.dense import read_ply_points

        scene = read_ply_points(run.dense_ply)[0]
    return build_evidence(cameras, building_points, cfg, maps or None, scene, ground_plane)


class BimDepth:
    """Ray casting of one BIM mesh under any similarity (the rays move, the scene stays)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        V = np.asarray(vertices, np.float64)
        F = np.asarray(faces, np.int64)
        if len(F) == 0:
            raise InputError("the BIM mesh has no faces; re-export the BIM as a triangle mesh")
        # Centred: BIM coordinates far from the origin lose precision in float32.
        self.centre = V.mean(0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor((V - self.centre).astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32))
        )

    def cast(self, T: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(range along each unit SfM-frame ray to the posed BIM [N], inf on a miss; cosine between the ray
        and the hit face's normal [N], negative when the face is seen from its front)."""
        import open3d as o3d

        s, R, t = sim3.decompose_sim3(T)
        ob = (origins - t) @ R / s - self.centre  # x_b = R^T (x - t) / s, centred
        db = dirs @ R
        rays = np.concatenate([ob, db], 1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t_hit = ans["t_hit"].numpy().astype(np.float64) * s
        n = ans["primitive_normals"].numpy().astype(np.float64)
        return t_hit, np.einsum("ij,ij->i", n, db)


def _pixel_states(ev: Evidence, bim: BimDepth, T: np.ndarray, cfg: VerifyConfig) -> dict[str, np.ndarray]:
    """Per evidence pixel under pose ``T``: where the BIM is hit, visible, agrees with the observed depth
    (within the tolerance and the fine one), lies in front of it or behind it, faces the camera, is
    stepped through as above the as-built top."""
    T = np.asarray(T, np.float64)
    r, cos_n = bim.cast(T, ev.origins, ev.dirs)
    above = np.zeros(len(r), bool)
    if ev.top is not None:
        # BIM surfaces above the as-built top may not be built yet: looked through, like the cameras do.
        r, cos_n, above = _through_unbuilt(ev, bim, T, r, cos_n)
    hit = np.isfinite(r)
    obs = ev.observed > 0
    ro = ev.observed
    tol = ev.tol
    visible = hit & (~obs | (r <= ro + tol))
    return {
        "hit_obs": hit & obs,
        "visible": visible,
        "agree": hit & obs & (np.abs(r - ro) <= tol),
        "fine": hit & obs & (np.abs(r - ro) <= cfg.fine_tolerance * ev.scale),
        "violate": hit & obs & (r < ro - tol),
        "hidden": hit & obs & (r > ro + tol),
        "front": (cos_n < 0) & visible,
        "above": above,
    }


def _terms(
    ev: Evidence,
    px: Mapping[str, np.ndarray],
    cfg: VerifyConfig,
    footprint: float | None,
    where: np.ndarray | None = None,
) -> dict[str, float]:
    """The verification terms of the pixel states ``px`` over the evidence pixels ``where`` (all: None)."""
    sel = slice(None) if where is None else where
    p = {k: v[sel] for k, v in px.items()}
    building = ev.building[sel]
    n = len(building)
    union_vis = (p["visible"] | building).sum()
    n_obs = p["hit_obs"].sum()
    terms = {
        "support": float(p["agree"].sum() / max(1, union_vis)),
        "support_fine": float(p["fine"].sum() / max(1, union_vis)),
        "violation": float(p["violate"].sum() / max(1, n_obs)),
        "front": float(p["front"].sum() / max(1, p["visible"].sum())),
        "silhouette": float((p["visible"] & building).sum() / max(1, union_vis)),
        "footprint": float(footprint / 3.0) if footprint is not None else 0.0,
        "bim_pixels": float(p["visible"].sum() / max(1, n)),
        "above_built": float(p["above"].sum() / max(1, n)),
        "occluded": float(p["hidden"].sum() / max(1, n_obs)),
    }
    terms["score"] = verification_score(terms, cfg)
    return terms


def verify_pose(
    ev: Evidence, bim: BimDepth, T: np.ndarray, cfg: VerifyConfig, footprint: float | None = None
) -> dict[str, float]:
    """The verification terms and score of pose ``T`` (see the module docstring)."""
    return _terms(ev, _pixel_states(ev, bim, T, cfg), cfg, footprint)


def view_consistency(
    ev: Evidence, bim: BimDepth, T: np.ndarray, T_rival: np.ndarray, cfg: VerifyConfig
) -> dict[str, float | None]:
    """Does pose ``T`` explain the photos better than ``T_rival`` view after view, or only on the whole?

    The verification score of each selected view alone (the footprint term, the same for every view, left
    out), the paired differences ``T`` minus ``T_rival``: their mean, how many views ``T`` wins, and the
    paired t statistic (mean over its standard error; None with fewer than two views).
    A small margin that every view agrees on is a fact about the building (a near-symmetric footprint whose
    few asymmetric parts decide), a small margin that half the views contradict is a coin toss.
    """
    a, b = _pixel_states(ev, bim, T, cfg), _pixel_states(ev, bim, T_rival, cfg)
    d = np.array(
        [
            _terms(ev, a, cfg, None, ev.view == k)["score"] - _terms(ev, b, cfg, None, ev.view == k)["score"]
            for k in range(len(ev.cameras))
        ]
    )
    n = len(d)
    # a floor on the standard error keeps the statistic finite (JSON) where every view differs alike
    t = float(d.mean() / max(float(d.std(ddof=1)) / np.sqrt(n), 1e-9)) if n >= 2 else None
    return {"views": n, "wins": int((d > 0).sum()), "mean": float(d.mean()) if n else None, "t": t}


@dataclass
class Verifier:
    """One yardstick for every stage: the evidence, the BIM's ray caster, the weights, and optionally the
    footprint score of a pose (the caller's, see ``bim_align.align.initial.make_verifier``)."""

    evidence: Evidence
    bim: BimDepth
    cfg: VerifyConfig
    footprint: Callable[[np.ndarray], float] | None = None

    def __call__(self, T: np.ndarray) -> dict[str, float]:
        T = np.asarray(T, np.float64)
        return verify_pose(
            self.evidence, self.bim, T, self.cfg, None if self.footprint is None else self.footprint(T)
        )

    def consistency(self, T: np.ndarray, T_rival: np.ndarray) -> dict[str, float | None]:
        """``view_consistency`` of ``T`` over ``T_rival`` on this verifier's evidence."""
        return view_consistency(
            self.evidence, self.bim, np.asarray(T, np.float64), np.asarray(T_rival, np.float64), self.cfg
        )


def _through_unbuilt(
    ev: Evidence, bim: BimDepth, T: np.ndarray, r: np.ndarray, cos_n: np.ndarray, passes: int = 16
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ranges and facing of the first BIM surface not above the as-built top along each ray (surfaces
    above it are stepped through, at most ``passes`` of them: two per slab or wall crossed); and which
    rays stepped through one. A ray still above the top after that sees nothing."""
    r, cos_n = r.copy(), cos_n.copy()
    through = np.zeros(len(r), bool)
    todo = np.arange(len(r))
    for k in range(passes + 1):
        ok = np.isfinite(r[todo])
        up = np.zeros(len(todo), bool)
        up[ok] = ev.top.above(ev.origins[todo[ok]] + ev.dirs[todo[ok]] * r[todo[ok], None], ev.tol)
        # the far side of an unbuilt slab or wall (seen from inside) is stepped through too
        up |= ok & through[todo] & (cos_n[todo] > 0)
        todo = todo[up]
        if len(todo) == 0:
            break
        through[todo] = True
        if k == passes:
            r[todo] = np.inf
            break
        step = r[todo] + 1e-3 * ev.tol
        r2, c2 = bim.cast(T, ev.origins[todo] + ev.dirs[todo] * step[:, None], ev.dirs[todo])
        r[todo], cos_n[todo] = step + r2, c2
    return r, cos_n, through


def verification_score(terms: Mapping[str, float], cfg: VerifyConfig) -> float:
    return float(
        cfg.w_support * terms["support"]
        + cfg.w_fine * terms.get("support_fine", 0.0)
        + cfg.w_silhouette * terms["silhouette"]
        + cfg.w_footprint * terms.get("footprint", 0.0)
        - cfg.w_violation * terms["violation"]
        - cfg.w_back * (1.0 - terms["front"])
    )


def visible_samples(
    ev: Evidence, bim: BimDepth, T: np.ndarray, points: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """[P] bool: which BIM surface samples (BIM frame, with unit normals) some view can see under ``T``.

    Seen = above the as-built ground (when known), inside the view, facing it, the first BIM surface
    along its ray (not hidden by the BIM itself) and not behind the observed surface at that pixel.
    """
    T = np.asarray(T, np.float64)
    X = sim3.apply(T, points)
    Nw = sim3.apply_rotation(T, normals)
    seen = np.zeros(len(X), bool)
    above = np.ones(len(X), bool)
    if ev.ground is not None:  # underground parts are hidden
        above = X @ ev.ground[:3] + ev.ground[3] > -ev.tol
    for i, cam in enumerate(ev.cameras):
        todo = np.flatnonzero(above & ~seen)
        if len(todo) == 0:
            break
        uv, z = cam.project(X[todo])
        u, v = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        ok = (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        d = X[todo] - cam.center
        rng_pt = np.linalg.norm(d, axis=1)
        ok &= np.einsum("ij,ij->i", Nw[todo], d) < 0
        idx = todo[ok]
        if len(idx) == 0:
            continue
        dirs = d[ok] / rng_pt[ok, None]
        r, _ = bim.cast(T, np.repeat(cam.center[None], len(idx), 0), dirs)
        first = r >= rng_pt[ok] - ev.tol
        ro = ev.observed[ev.view == i][v[ok] * cam.width + u[ok]]
        first &= (ro <= 0) | (rng_pt[ok] <= ro + ev.tol)
        seen[idx[first]] = True
    return seen
