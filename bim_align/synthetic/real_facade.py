"""A real-photo facade case with ground truth, built from a photo set with surveyed cameras.

From ``../shared/data/real/herz-jesus-p8`` (photos + laser-registered cameras): match SIFT features
between every pair of photos, keep the matches the true cameras' epipolar geometry allows, chain
them into tracks and triangulate each track with the true cameras; mesh the points into a facade
BIM (a 2.5D height field over the facade's plane: the facade's relief on a grid, holes filled only
where the facade continues around them); put that mesh in its own building frame (Z-up, mm, far
origin) through a known similarity; and make correspondences from the triangulated points (their
observed keypoints, and their BIM coordinates), plus 3D pairs for the manual baseline. The result
is a survey folder like the generator's (``images/``, ``cameras.json``, ``site.json`` with
``bim_to_world``, ``correspondences.json``, ``bim/model.obj``), without label or depth maps.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.synthetic.annotate import farthest_point_order
from bim_align.synthetic.bim_file import BIM_DECIMALS, UNIT_M, write_obj, write_ply
from bim_align.synthetic.generate import GENERATOR_VERSION, _dump_json, _prepare_out_dir

DEFAULT_SOURCE = Path(__file__).resolve().parents[3] / "shared" / "data" / "real" / "herz-jesus-p8"
"""The photo set beside the project checkout (``../shared`` from the repository root)."""


@dataclass
class FacadeCaseConfig:
    width: int = 768
    """Photos are written (and matched) at this width."""
    max_features: int = 0
    """SIFT keypoints per photo (0: all that pass the contrast threshold)."""
    contrast_threshold: float = 0.01
    """SIFT contrast threshold (OpenCV's default 0.04 finds few points on plain stone walls)."""
    ratio: float = 0.8
    """Lowe's ratio test."""
    epipolar_px: float = 1.5
    """Largest Sampson distance of a match under the true cameras."""
    max_reproj_px: float = 1.5
    """Largest reprojection error of a triangulated track in any of its views."""
    min_angle_deg: float = 2.0
    """Smallest triangulation angle of a track."""
    cell_m: float = 0.15
    """Height-field grid step of the facade mesh."""
    min_points_per_cell: int = 2
    fill_cells: int = 3
    """Holes up to this many cells across are filled (the facade continues around them)."""
    units: str = "mm"
    corr_per_image: int = 12
    corr_max_reproj_px: float = 1.0
    corr_mesh_tol_m: float = 0.04
    """A correspondence's point and the mesh hit of its pixel ray must agree within this."""
    n_pairs: int = 30
    pair_noise_m: float = 0.02
    jpeg_quality: int = 95
    seed: int = 0


def load_gt_cameras(src: Path, width: int) -> dict[str, Camera]:
    """The set's cameras, scaled to images ``width`` pixels wide."""
    p = src / "gt_cameras.json"
    if not p.is_file():
        raise InputError(
            f"{src} has no gt_cameras.json; give the herz-jesus-p8 folder of ../shared/data/real"
        )
    d = json.loads(p.read_text())
    cams = {}
    for name, c in sorted(d["images"].items()):
        W, H = int(c["width"]), int(c["height"])
        w, h = width, round(H * width / W)
        S = np.diag([w / W, h / H, 1.0])
        K = S @ np.asarray(c["K"], np.float64)
        M = np.eye(4)
        M[:3, :3] = np.asarray(c["R"], np.float64)
        M[:3, 3] = np.asarray(c["t"], np.float64)
        cams[name] = Camera(name, K, M, w, h, "PINHOLE", [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    return cams


def projection(cam: Camera) -> np.ndarray:
    return cam.K @ cam.cam_from_world[:3]


def fundamental(a: Camera, b: Camera) -> np.ndarray:
    """F with x_b^T F x_a = 0 (pixels) from two known cameras."""
    R = b.R @ a.R.T
    t = b.t - R @ a.t
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(b.K).T @ tx @ R @ np.linalg.inv(a.K)


def sampson(F: np.ndarray, xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Sampson distance (px) of point pairs [N,2] under F."""
    ha = np.c_[xa, np.ones(len(xa))]
    hb = np.c_[xb, np.ones(len(xb))]
    Fa = ha @ F.T
    Fb = hb @ F
    num = np.sum(hb * Fa, axis=1) ** 2
    den = Fa[:, 0] ** 2 + Fa[:, 1] ** 2 + Fb[:, 0] ** 2 + Fb[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-12))


def triangulate(Ps: list[np.ndarray], xs: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of one point from projection matrices and pixels [V,2]."""
    A = []
    for P, (u, v) in zip(Ps, xs):
        A.append(u * P[2] - P[0])
        A.append(v * P[2] - P[1])
    _, _, Vt = np.linalg.svd(np.asarray(A))
    X = Vt[-1]
    return X[:3] / X[3]


class _UnionFind:
    def __init__(self) -> None:
        self.parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(self, a: tuple[int, int]) -> tuple[int, int]:
        self.parent.setdefault(a, a)
        while self.parent[a] != a:
            self.parent[a] = self.parent[self.parent[a]]
            a = self.parent[a]
        return a

    def union(self, a: tuple[int, int], b: tuple[int, int]) -> None:
        ra, rb = self.find(a), self.find(b)
        if ra != rb:
            self.parent[max(ra, rb)] = min(ra, rb)


@dataclass
class Track:
    X: np.ndarray
    """World point [3]."""
    obs: dict[str, np.ndarray]
    """Image name -> observed pixel [2]."""
    reproj_px: float
    """Largest reprojection error over its views."""


def match_and_triangulate(
    images: dict[str, np.ndarray], cams: dict[str, Camera], cfg: FacadeCaseConfig
) -> list[Track]:
    """Tracks of SIFT matches consistent with the true cameras, triangulated with them.

    ``images`` may be larger than the cameras (features found at the source resolution are scaled
    to the cameras' pixels).
    """
    names = sorted(images)
    sift = cv2.SIFT_create(nfeatures=cfg.max_features, contrastThreshold=cfg.contrast_threshold)
    kps, descs = [], []
    for n in names:
        k, d = sift.detectAndCompute(cv2.cvtColor(images[n], cv2.COLOR_BGR2GRAY), None)
        f = cams[n].width / images[n].shape[1]
        # OpenCV puts pixel centres at integers, our cameras at +0.5.
        kps.append((np.array([p.pt for p in k], np.float64).reshape(-1, 2) + 0.5) * f)
        descs.append(d)
    matcher = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 64})
    uf = _UnionFind()
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            m = matcher.knnMatch(descs[i], descs[j], k=2)
            good = [a for a, b in (p for p in m if len(p) == 2) if a.distance < cfg.ratio * b.distance]
            if not good:
                continue
            qi = np.array([g.queryIdx for g in good])
            tj = np.array([g.trainIdx for g in good])
            F = fundamental(cams[names[i]], cams[names[j]])
            ok = sampson(F, kps[i][qi], kps[j][tj]) < cfg.epipolar_px
            for a, b in zip(qi[ok], tj[ok]):
                uf.union((i, int(a)), (j, int(b)))
    groups: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in list(uf.parent):
        groups.setdefault(uf.find(node), []).append(node)
    Ps = [projection(cams[n]) for n in names]
    tracks = []
    for members in groups.values():
        views = [v for v, _ in members]
        if len(members) < 2 or len(set(views)) != len(views):
            continue  # a feature matched twice in one image: ambiguous
        xs = np.array([kps[v][k] for v, k in members])
        X = triangulate([Ps[v] for v in views], xs)
        err, ang_ok, front = 0.0, False, True
        dirs = []
        for v, x in zip(views, xs):
            c = cams[names[v]]
            uv, z = c.project(X)
            front &= bool(z[0] > 0)
            err = max(err, float(np.linalg.norm(uv[0] - x)))
            d = X - c.center
            dirs.append(d / np.linalg.norm(d))
        dirs = np.array(dirs)
        cosmin = float(np.min(dirs @ dirs.T))
        ang_ok = np.degrees(np.arccos(np.clip(cosmin, -1, 1))) >= cfg.min_angle_deg
        if front and ang_ok and err <= cfg.max_reproj_px:
            tracks.append(Track(X, {names[v]: x for v, x in zip(views, xs)}, err))
    return tracks


@dataclass
class FacadeFrame:
    """The facade's plane frame in the world: x along it, y its normal (towards the cameras), z up."""

    origin: np.ndarray
    R: np.ndarray
    """Rows: the frame's axes in world coordinates (x_f = R (x_w - origin))."""


def facade_frame(X: np.ndarray, cams: dict[str, Camera]) -> FacadeFrame:
    """Plane of the points (least squares after a robust trim), up from the cameras' mean 'down'."""
    keep = np.ones(len(X), bool)
    for _ in range(3):
        mu = X[keep].mean(axis=0)
        _, _, Vt = np.linalg.svd(X[keep] - mu, full_matrices=False)
        n = Vt[2]
        d = np.abs((X - mu) @ n)
        keep = d < max(3.0 * np.median(d[keep]), 0.05)
    centres = np.array([cam.center for cam in cams.values()])
    if np.mean((centres - mu) @ n) < 0:
        n = -n  # the normal faces the cameras (out of the building)
    down = np.mean([cam.R[1] for cam in cams.values()], axis=0)
    up = -down - (-down @ n) * n
    up /= np.linalg.norm(up)
    x = np.cross(n, up)  # (x, n, up) right-handed
    return FacadeFrame(mu, np.stack([x, n, up]))


def _nan(fn, a: np.ndarray) -> np.ndarray:
    """``fn`` (nanmean, nanmedian) over axis 0, NaN where every entry is NaN, without the warning."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return fn(a, axis=0)


def heightfield_mesh(
    P: np.ndarray, cell: float, min_pts: int, fill: int
) -> tuple[np.ndarray, np.ndarray, dict]:
    """A 2.5D mesh of facade-frame points [N,3] (y = relief): median relief per grid cell, small holes
    filled from their neighbours, triangles on the supported cells. Returns (vertices, faces, stats)."""
    lo = P[:, [0, 2]].min(axis=0)
    ij = np.floor((P[:, [0, 2]] - lo) / cell).astype(int)
    nx, nz = ij.max(axis=0) + 1
    grid = np.full((nx, nz), np.nan)
    count = np.zeros((nx, nz), int)
    order = np.lexsort((ij[:, 1], ij[:, 0]))
    keys = ij[order]
    ys = P[order, 1]
    split = np.flatnonzero(np.any(np.diff(keys, axis=0) != 0, axis=1)) + 1
    for k, part in zip(np.split(keys, split), np.split(ys, split)):
        count[k[0, 0], k[0, 1]] = len(part)
        if len(part) >= min_pts:
            grid[k[0, 0], k[0, 1]] = float(np.median(part))
    measured = np.isfinite(grid)
    # Fill holes: closing of the support mask (the facade continues across small gaps) ...
    m8 = measured.astype(np.uint8)
    kern = np.ones((2 * fill + 1, 2 * fill + 1), np.uint8)
    support = cv2.morphologyEx(m8, cv2.MORPH_CLOSE, kern).astype(bool)
    # ... keep only the largest connected part (stray points off the facade make islands) ...
    n_lab, lab = cv2.connectedComponents(support.astype(np.uint8), connectivity=4)
    if n_lab > 2:
        sizes = np.bincount(lab.ravel())[1:]
        support = lab == 1 + int(np.argmax(sizes))
    # ... and give filled cells the mean of their measured neighbours, repeatedly.
    g = np.where(measured & support, grid, np.nan)
    for _ in range(4 * fill):
        miss = support & ~np.isfinite(g)
        if not miss.any():
            break
        pad = np.pad(g, 1, constant_values=np.nan)
        nb = np.stack(
            [
                pad[1 + di : 1 + di + nx, 1 + dj : 1 + dj + nz]
                for di in (-1, 0, 1)
                for dj in (-1, 0, 1)
                if (di, dj) != (0, 0)
            ]
        )
        mean = _nan(np.nanmean, nb)
        g = np.where(miss & np.isfinite(mean), mean, g)
    support &= np.isfinite(g)
    # A 3x3 median over supported cells removes single-cell spikes.
    pad = np.pad(g, 1, constant_values=np.nan)
    nb = np.stack([pad[1 + di : 1 + di + nx, 1 + dj : 1 + dj + nz] for di in (-1, 0, 1) for dj in (-1, 0, 1)])
    g = np.where(support, _nan(np.nanmedian, nb), np.nan)
    # Vertices at cell corners: the mean relief of the supported cells around each corner.
    pg = np.pad(g, 1, constant_values=np.nan)
    corners = np.stack([pg[a : a + nx + 1, b : b + nz + 1] for a in (0, 1) for b in (0, 1)])
    cy = _nan(np.nanmean, corners)
    vid = -np.ones((nx + 1, nz + 1), int)
    used = np.zeros((nx + 1, nz + 1), bool)
    ci, cj = np.nonzero(support)
    for di in (0, 1):
        for dj in (0, 1):
            used[ci + di, cj + dj] = True
    vi, vj = np.nonzero(used)
    vid[vi, vj] = np.arange(len(vi))
    V = np.stack([lo[0] + vi * cell, cy[vi, vj], lo[1] + vj * cell], 1)
    a, b, c, d = vid[ci, cj], vid[ci + 1, cj], vid[ci + 1, cj + 1], vid[ci, cj + 1]
    # Wound so the normal points to +y (out of the facade, towards the cameras).
    F = np.concatenate([np.stack([a, c, b], 1), np.stack([a, d, c], 1)])
    stats = {
        "cells": int(support.sum()),
        "measured_cells": int((measured & support).sum()),
        "grid": [int(nx), int(nz)],
        "cell_m": cell,
        "points": len(P),
    }
    return V, F, stats


def build_real_facade_case(
    out_dir: str | Path, src: str | Path | None = None, cfg: FacadeCaseConfig | None = None
) -> dict:
    """Write the real-facade survey folder into ``out_dir`` (cleared first); returns a summary."""
    import open3d as o3d

    cfg = cfg or FacadeCaseConfig()
    src = Path(src) if src is not None else DEFAULT_SOURCE
    t0 = time.perf_counter()
    cams = load_gt_cameras(src, cfg.width)
    out = Path(out_dir)
    _prepare_out_dir(out)
    (out / "images").mkdir()
    images = {}
    for name, cam in cams.items():
        img = cv2.imread(str(src / "images" / name), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"{src / 'images' / name} is missing or unreadable")
        images[name] = img  # features at the source resolution: more points on the plain walls
        small = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        _, buf = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        (out / "images" / name).write_bytes(buf.tobytes())
    tracks = match_and_triangulate(images, cams, cfg)
    if len(tracks) < 500:
        raise InputError(
            f"{src}: only {len(tracks)} tracks triangulated; the photo set or cameras are not usable"
        )
    X = np.array([t.X for t in tracks])
    fr = facade_frame(X, cams)
    Pf = (X - fr.origin) @ fr.R.T
    # Points far off the facade's slab (trees, the street) are not the facade.
    near = np.abs(Pf[:, 1] - np.median(Pf[:, 1])) < 4.0
    V, F, mstats = heightfield_mesh(Pf[near], cfg.cell_m, cfg.min_points_per_cell, cfg.fill_cells)
    Vw = V @ fr.R + fr.origin

    # The BIM frame: the facade frame turned half a turn about up, so y points into the building
    # (x along the facade, z up), in mm, with a far origin.
    rng = np.random.default_rng(cfg.seed)
    unit = UNIT_M[cfg.units]
    A = np.diag([-1.0, -1.0, 1.0])
    origin_m = rng.uniform(200.0, 800.0, 3) * rng.choice([-1.0, 1.0], 3)
    B_from_F = np.eye(4)
    B_from_F[:3, :3] = A / unit
    B_from_F[:3, 3] = origin_m / unit
    F_from_W = np.eye(4)
    F_from_W[:3, :3] = fr.R
    F_from_W[:3, 3] = -fr.R @ fr.origin
    B_from_W = B_from_F @ F_from_W
    bim_to_world = np.linalg.inv(B_from_W)
    bim_v = np.round(Vw @ B_from_W[:3, :3].T + B_from_W[:3, 3], BIM_DECIMALS)
    (out / "bim").mkdir()
    write_obj(out / "bim" / "model.obj", bim_v, F, ["BIM-Align real facade case (herz-jesus-p8)"])
    _dump_json(
        out / "bim" / "model_elements.json",
        {"face_element": ["F0001"] * len(F), "elements": {"F0001": "IfcWall"}},
    )
    world_mesh_v = bim_v @ bim_to_world[:3, :3].T + bim_to_world[:3, 3]
    write_ply(out / "asbuilt_building.ply", world_mesh_v, F)
    write_ply(out / "site_mesh.ply", world_mesh_v, F)
    _dump_json(out / "cameras.json", {"cameras": [cams[n].to_json() for n in sorted(cams)]})

    # Correspondences: well-triangulated points on the mesh, at their observed keypoints.
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(world_mesh_v.astype(np.float32)), o3d.core.Tensor(F.astype(np.uint32))
    )
    good = [
        t for t, k in zip(tracks, near) if k and len(t.obs) >= 3 and t.reproj_px <= cfg.corr_max_reproj_px
    ]
    Xg = np.array([t.X for t in good])
    d_mesh = scene.compute_distance(o3d.core.Tensor(Xg.astype(np.float32))).numpy()
    good = [t for t, d in zip(good, d_mesh) if d < cfg.corr_mesh_tol_m]
    corr = []
    by_image: dict[str, list[int]] = {}
    for k, t in enumerate(good):
        for n in t.obs:
            by_image.setdefault(n, []).append(k)
    q = lambda X: np.round(X @ B_from_W[:3, :3].T + B_from_W[:3, 3], BIM_DECIMALS)
    for name in sorted(by_image):
        cam = cams[name]
        idx = np.array(by_image[name])
        px = np.array([good[k].obs[name] for k in idx])
        o, d = cam.rays(px)
        rays = np.concatenate([o, d], 1).astype(np.float32)
        hit_t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        Xk = np.array([good[k].X for k in idx])
        dist = np.linalg.norm(Xk - cam.center, axis=1)
        on = np.isfinite(hit_t) & (np.abs(hit_t - dist) < cfg.corr_mesh_tol_m)
        idx, px = idx[on], px[on]
        pick = farthest_point_order(rng, px, cfg.corr_per_image)
        for j in pick:
            corr.append(
                {
                    "image": name,
                    "pixel": [float(px[j][0]), float(px[j][1])],
                    "bim": [float(v) for v in q(good[idx[j]].X)],
                }
            )
    pair_idx = farthest_point_order(rng, np.array([t.X for t in good]).reshape(-1, 3), cfg.n_pairs)
    pairs = []
    for j in pair_idx:
        Xw = good[j].X
        pairs.append(
            {
                "bim": [float(v) for v in q(Xw)],
                "asbuilt": [float(v) for v in Xw + rng.normal(0, cfg.pair_noise_m / np.sqrt(3), 3)],
            }
        )
    alpha = 100.0 * unit
    _dump_json(
        out / "correspondences.json",
        {"alpha_cm_per_bim_unit": alpha, "correspondences": corr, "pairs": pairs},
    )
    reproj = np.array([t.reproj_px for t in tracks])
    ext = Vw.max(axis=0) - Vw.min(axis=0)
    summary = {
        "out_dir": str(out),
        "kind": "real-facade",
        "n_images": len(cams),
        "n_tracks": len(tracks),
        "n_correspondences": len(corr),
        "n_pairs": len(pairs),
        "n_bim_faces": len(F),
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    _dump_json(
        out / "site.json",
        {
            "seed": cfg.seed,
            "preset": "real",
            "generator_version": GENERATOR_VERSION,
            "kind": "real-facade",
            "source": str(src),
            "bim_to_world": bim_to_world.tolist(),
            "alpha_cm_per_bim_unit": alpha,
            "units": cfg.units,
            "up_axis": "Z",
            "world_up": fr.R[2].tolist(),
            "label_names": {},
            "bim_file": "bim/model.obj",
            "bim_elements_file": "bim/model_elements.json",
            "bim_format": "obj",
            "bim_declares": {"units": None, "up_axis": None},
            "bim_origin_m": origin_m.tolist(),
            "n_images": len(cams),
            "image_size": [cams[next(iter(cams))].width, cams[next(iter(cams))].height],
            "building_scale_m": float(np.linalg.norm(ext)),
            "triangulation": {
                "tracks": len(tracks),
                "median_views": float(np.median([len(t.obs) for t in tracks])),
                "reproj_px_median": float(np.median(reproj)),
                "reproj_px_max": float(reproj.max()),
            },
            "facade_mesh": {**mstats, "extent_m": ext.tolist()},
            "correspondence_pixels": "observed SIFT keypoints of tracks triangulated with the true cameras",
            "depth_kind": None,
        },
    )
    return summary
