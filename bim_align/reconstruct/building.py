"""Extract the building from the dense cloud (paper 2.2): ground removal, then DBSCAN, largest cluster.

Every tolerance is a multiple of the cloud's own median neighbour spacing. The ground is the large
RANSAC plane whose normal, turned towards the cameras, lies within ``ground_max_tilt_deg`` of the
cameras' gravity (``gravity_up``: UAV and handheld photos are taken with the horizon level, so up
is the direction most perpendicular to every image-right axis; ``align.up_axis`` owns that rule)
and that has the rest of the scene above it. Points within the ground's own noise above it
(``ground_noise_sigmas`` standard deviations, measured below the plane) are ground too. A plane mostly vertical to that up (a facade) is never
taken for the ground: on a real facade survey a 50-degree tolerance against the mean image-up
(which leans with the cameras' pitch) accepted a plane 24 degrees off and removed 16,718 facade
points. Every candidate's tilt is kept in the summary, and a rejected one says why.

Site clutter (issue 14): DBSCAN alone keeps whatever touches the building (containers and huts
against a facade, heaps, the ground at the wall base) and loses facade pieces that MVS split off.
With a ground plane, the clusters are therefore looked at from above (``footprint_filter``): the
building's footprint is the set of grid cells whose points rise to at least ``FOOTPRINT_TALL_FRACTION``
of the main cluster's height, closed and hole-filled (a textureless roof has points only on its
parapet), small components dropped (a crane mast). Every clustered point over that footprint is kept
(facade pieces of other clusters come back), every point beside it is dropped (low clutter). On the
zoo tuning sites 0 and 1 the main cluster held 7.6 % / 3.3 % container points and 3 % ground.
A scaffold rises over the parapet: its top made a fringe of "roof" cells outside the walls that the
closing joined to the footprint, so a roof cell stands at the roof level or on a step up at least
``ROOF_STEP_MIN_WIDTH`` of the height wide (``roof_cells``). What is left of a scaffold (tuning site 7:
about 10 % of the kept points) are its lower lifts, whose ledgers, rails and toe boards fill a column
as densely as a wall with windows; neither the points behind a vertical layer, nor its thickness,
local eigenvalue shape or see-through votes in the depth maps told them apart on the tuning sites. Nor
did a height band empty along a layer of wall cells (pooled 0.3 H along the facade, gap 0.08 H): it took
site 7's precision from 0.838 to 0.930 but cut recall on sites 0 / 1 from 0.901 / 0.880 to 0.837 / 0.847
(their walls have textureless bands with no stereo points; gaps of 0.12 H and 0.16 H did no better).
The photos tell them apart: the pipeline's building stage (``priors.building_vote``) passes a
``point_filter`` that drops the points the views seeing them call not building.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bim_align.artifacts import BuildingCloudArtifact, DenseCloudArtifact, ReconstructionArtifact
from bim_align.errors import InputError, StageError
from bim_align.geometry import camera_gravity, camera_up, median_spacing, ransac_plane
from bim_align.io.colmap import read_sparse_model
from bim_align.reconstruct.config import BuildingConfig
from bim_align.reconstruct.dense import read_ply_points, write_ply
from bim_align.run_folder import RunFolder, atomic_file


def gravity_up(centers: np.ndarray, rotations: np.ndarray) -> tuple[np.ndarray, str]:
    """(unit up in the SfM frame, how it was found): the cameras' gravity (``geometry.camera_gravity``:
    level horizons, else the mean image-up), the mean image-up when even that is inconsistent."""
    up, method, _ = camera_gravity(rotations)
    if up is not None:
        return up, f"cameras' gravity ({method})"
    return camera_up(rotations), f"mean image-up ({method})"


def _ground_verdict(cams_above: float, tilt: float, scene_above: float, max_tilt: float) -> str | None:
    """Why a plane is not the ground, or None when it is."""
    if tilt > max_tilt:
        return f"tilted {tilt:.1f} deg from the cameras' up (building.ground_max_tilt_deg {max_tilt:g})"
    if cams_above < 0.9:
        return f"only {cams_above:.0%} of the cameras above it"
    if scene_above < 0.5:
        return f"only {scene_above:.0%} of the scene above it"
    return None


def find_ground_plane(
    points: np.ndarray,
    centers: np.ndarray,
    up: np.ndarray,
    distance: float,
    cfg: BuildingConfig,
    seed: int = 0,
) -> tuple[np.ndarray | None, dict]:
    """Largest plane that is below the cameras, faces ``up`` (within ``ground_max_tilt_deg``), and has
    the scene above it.

    Returns (plane [a,b,c,d] with unit normal towards the cameras, or None; diagnostics).
    """
    remaining = np.arange(len(points))
    best: tuple[int, np.ndarray] | None = None
    tried = []
    for _ in range(cfg.ground_candidates):
        if len(remaining) < 3 * 10:
            break
        plane, inl = ransac_plane(points[remaining], distance, cfg.ransac_iterations, seed=seed)
        side = centers @ plane[:3] + plane[3]
        if np.median(side) < 0:
            plane = -plane
            side = -side
        cams_above = round(float((side > 0).mean()), 3)
        sd = points @ plane[:3] + plane[3]
        others_above = (
            float((sd[np.setdiff1d(np.arange(len(points)), remaining[inl])] > -distance).mean())
            if len(inl) < len(points)
            else 1.0
        )
        tilt = float(np.degrees(np.arccos(np.clip(plane[:3] @ up, -1.0, 1.0))))
        why = _ground_verdict(cams_above, tilt, others_above, cfg.ground_max_tilt_deg)
        tried.append(
            {
                "inliers": len(inl),
                "tilt_deg": round(tilt, 2),
                "cams_above": cams_above,
                "scene_above": round(others_above, 3),
                "ground": why is None,
                "rejected": why,
            }
        )
        if why is None and (best is None or len(inl) > best[0]):
            best = (len(inl), plane)
        remaining = np.delete(remaining, inl)
    info: dict = {"candidates": tried}
    if best is None:
        info["ground_rejected"] = (
            "no RANSAC plane qualified as the ground, nothing removed as ground: "
            + "; ".join(f"{c['inliers']} points: {c['rejected']}" for c in tried)
        )
    return (best[1] if best else None), info


def ground_noise(signed_distance: np.ndarray, distance: float) -> float:
    """Robust standard deviation of the ground's MVS noise from the points below the ground plane
    (nothing stands there, so they are noise only): their median depth below it over the half-normal's
    0.674. Only points within 20 RANSAC distances count (a basement pit is not noise); 0 when fewer
    than 100 points lie below."""
    below = -signed_distance[(signed_distance < 0) & (signed_distance > -20 * distance)]
    if len(below) < 100:
        return 0.0
    return float(np.median(below) / 0.6745)


def smooth_to_local_planes(P: np.ndarray, k: int, max_residual: float) -> tuple[np.ndarray, np.ndarray]:
    """Project each point onto the plane fitted (PCA) to its ``k`` nearest neighbours.

    MVS noise is mostly along the viewing rays, i.e. across the surface; the local plane averages
    it out. Points farther than ``max_residual`` from their local plane are dropped (returned mask
    False) rather than moved: they are stray points, not noisy surface samples.
    """
    from scipy.spatial import cKDTree

    _, nn = cKDTree(P).query(P, k=k)
    nb = P[nn]
    centroid = nb.mean(1)
    Q = nb - centroid[:, None, :]
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", Q, Q))
    normal = vecs[:, :, 0]
    res = np.einsum("ni,ni->n", P - centroid, normal)
    keep = np.abs(res) <= max_residual
    return (P - res[:, None] * normal)[keep], keep


FOOTPRINT_TALL_FRACTION = 0.5
"""Wall cells rise from below this fraction of the main cluster's height to above it; roof cells hold
only points above it (containers, huts and cars stay below; a crane jib has no wall cells)."""
FOOTPRINT_WALL_FILL = 0.25
"""A wall cell has points in at least this fraction of its height bins: a scaffold's open tubes and a
crane mast's lattice have fewer (zoo tuning site 7: building wall cells median 0.46, 10th percentile 0.31;
scaffold cells median 0.29, its ledgers, guard rails and toe boards at every lift). 0.30 dropped 4 % of the
scaffold on site 7 but cost the U-shaped tuning site 13 % recall, so it stays."""
ROOF_LEVEL_MARGIN = 0.05
"""Roof cells whose lowest point lies more than this fraction of the building height above the roof level
(the median lowest point of the roof cells) are a step up; zoo tuning site 7: building roof cells at
0.85 H, the scaffold's top lift and guard rails over the parapet at 0.95 H (median)."""
ROOF_STEP_MIN_WIDTH = 0.08
"""A step up is roof only where it is at least this fraction of the building height wide (a pitched roof,
a stair core, an upper storey); a scaffold's top over the parapet or a crane is a narrower fringe
(generator seed 0, T-shaped with a core: 0.15 lost 7 % recall, 0.08 1 %)."""
FOOTPRINT_MIN_COMPONENT = 0.15
"""Footprint components smaller than this fraction of the largest one are dropped (a crane jib or mast)."""
ROOF_MAX_FRACTION = 1.25
"""Roof cells and kept points lie at most this multiple of the main cluster's height above the ground
(a crane jib higher up is not roof; a roof plant room is lower)."""
OTHER_CLUSTER_OVER = 0.8
"""Share of a non-main cluster's points over the footprint for it to join the building."""
GROUND_BAND = -2
"""``footprint_filter`` label of a point within the ground's noise band (``BuildingConfig.ground_noise_sigmas``):
not clustered and not used to find the footprint, kept when it stands over it (a wall's base)."""


def ground_frame(plane: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(uv [N,2] coordinates in the ground plane, h [N] height above it) for a unit-normal plane."""
    n = np.asarray(plane[:3], np.float64)
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    return np.c_[points @ e1, points @ e2], points @ n + plane[3]


def roof_cells(
    hmin: np.ndarray, hmax: np.ndarray, cut: float, top: float, H: float, cell: float
) -> np.ndarray:
    """Cells holding only high points (``hmin > cut``, ``hmax <= top``) that are roof: at the roof level,
    or a step above it at least ``ROOF_STEP_MIN_WIDTH * H`` wide. A scaffold rising over the parapet
    leaves a narrow fringe of such cells outside the walls, which the closing and hole filling would
    otherwise join to the footprint (zoo tuning sites 1, 7: 7 % and 18 % of the kept points were scaffold)."""
    from scipy import ndimage

    roof = np.isfinite(hmin) & (hmin > cut) & (hmax <= top)
    if not roof.any():
        return roof
    step = roof & (hmin > float(np.median(hmin[roof])) + ROOF_LEVEL_MARGIN * H)
    k = max(1, round(ROOF_STEP_MIN_WIDTH * H / cell))
    return (roof & ~step) | ndimage.binary_opening(step, np.ones((k, k), bool))


def footprint_filter(
    uv: np.ndarray,
    h: np.ndarray,
    labels: np.ndarray,
    main: int,
    cell: float,
    tall_fraction: float = FOOTPRINT_TALL_FRACTION,
    wall_fill: float = FOOTPRINT_WALL_FILL,
    min_component: float = FOOTPRINT_MIN_COMPONENT,
) -> tuple[np.ndarray, dict]:
    """Points (of any cluster, ``labels >= 0``) that stand over the building's footprint.

    ``uv``/``h`` are ground-plane coordinates and heights, ``labels`` the DBSCAN labels and ``main``
    the largest cluster's label. The footprint is made of wall cells (points from low to high, densely
    stacked) and roof cells (only high points), closed, hole-filled (a textureless roof has points on
    its parapet only) and kept per component when it is large and has walls. Returns (keep, info).
    """
    from scipy import ndimage

    clustered = labels >= 0
    H = float(np.percentile(h[labels == main], 98))
    ij = np.clip(np.floor((uv - uv[clustered].min(0)) / cell).astype(np.int64) + 2, 0, None)
    shape = tuple(int(x) for x in ij[clustered].max(0) + 3)
    inside = clustered & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    ci, cj, hi = ij[inside, 0], ij[inside, 1], h[inside]
    hmax = np.full(shape, -np.inf)
    hmin = np.full(shape, np.inf)
    np.maximum.at(hmax, (ci, cj), hi)
    np.minimum.at(hmin, (ci, cj), hi)
    # distinct height bins per cell: how densely the column is stacked
    bins = np.unique(np.c_[ci, cj, np.floor(hi / cell).astype(np.int64)], axis=0)
    nbins = np.zeros(shape)
    np.add.at(nbins, (bins[:, 0], bins[:, 1]), 1)
    span = np.maximum(hmax - hmin, 0)
    cut = tall_fraction * H
    wall = (hmax >= cut) & (hmin <= cut) & (nbins >= wall_fill * np.maximum(1, np.ceil(span / cell)))
    top = ROOF_MAX_FRACTION * H
    roof = roof_cells(hmin, hmax, cut, top, H, cell)
    ring = ndimage.generate_binary_structure(2, 2)
    foot = ndimage.binary_fill_holes(ndimage.binary_closing(wall | roof, ring, border_value=0))
    comp, n = ndimage.label(foot, ring)
    if n:
        area = np.bincount(comp.ravel(), minlength=n + 1)
        walls = np.bincount(comp[wall], minlength=n + 1)
        area[0] = walls[0] = 0
        ok = (area >= min_component * area.max()) & (walls >= 0.1 * walls.max())
        foot = ok[comp]
    core = foot
    # One cell of slack: a wall's points straddle the cell boundary.
    foot = ndimage.binary_dilation(foot, ring)
    over = np.zeros(len(h), bool)
    over[inside] = foot[ci, cj]
    # A ground band's point (a wall's base, or the ground's noise beside it) only over the footprint
    # itself, without the slack.
    band = (labels == GROUND_BAND) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1])
    over[band] = core[ij[band, 0], ij[band, 1]]
    # Another cluster joins only when nearly all of it stands over the footprint (a facade piece MVS
    # split off); a crane whose jib crosses the roof does not.
    share = np.bincount(labels[over & clustered], minlength=labels.max() + 1) / np.maximum(
        1, np.bincount(labels[clustered])
    )
    joins = (labels == main) | ((labels >= 0) & (share[np.maximum(labels, 0)] >= OTHER_CLUSTER_OVER))
    keep = over & (h <= top) & (joins | (labels == GROUND_BAND))
    return keep, {
        "footprint_cells": int(foot.sum()),
        "footprint_cell": float(cell),
        "building_height": H,
        "footprint_components": int(n),
        "wall_cells": int(wall.sum()),
        "roof_cells": int(roof.sum()),
    }


PointFilter = Callable[[np.ndarray, float], tuple[np.ndarray, dict]]
"""(building points [M,3], their median spacing) -> (keep [M] bool, summary): a vote from above this layer."""


@dataclass
class BuildingSegmentation:
    points: np.ndarray
    """[M,3] the building cluster (voxel-downsampled cloud)."""
    colors: np.ndarray
    """[M,3] uint8."""
    ground_plane: np.ndarray | None
    """(a, b, c, d), unit normal towards the cameras, or None."""
    eps: float
    cluster_sizes: list[int]
    """All cluster sizes, largest first."""
    info: dict


def segment_building(
    P: np.ndarray,
    C: np.ndarray,
    centers: np.ndarray,
    rotations: np.ndarray,
    cfg: BuildingConfig,
    source: str = "the dense cloud",
    point_filter: PointFilter | None = None,
) -> BuildingSegmentation:
    """Voxel downsample, remove the ground, DBSCAN; keep the largest cluster. Pure (no files).

    ``point_filter`` (the photos' semantic vote, composed above this layer) drops kept points before the
    smoothing; its summary is ``info["semantic_vote"]``."""
    import open3d as o3d

    if len(P) < cfg.min_points * 2:
        raise StageError(f"{source} has {len(P)} points, too few to find a building")
    spacing0 = median_spacing(P)
    voxel = cfg.voxel_size_factor * spacing0
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(P, np.float64)))
    pc.colors = o3d.utility.Vector3dVector(np.asarray(C, np.float64) / 255.0)
    if voxel > 0:
        pc = pc.voxel_down_sample(voxel)
    P = np.asarray(pc.points)
    C = (np.asarray(pc.colors) * 255).round().astype(np.uint8)
    spacing = median_spacing(P)

    up, up_source = gravity_up(centers, rotations)
    plane = None
    ground_info: dict = {}
    keep = np.ones(len(P), bool)
    in_band = np.zeros(len(P), bool)
    if cfg.remove_ground:
        dist = cfg.ground_distance_factor * spacing
        plane, ground_info = find_ground_plane(P, centers, up, dist, cfg)
        if plane is not None:
            # Everything on or below the ground, and within its own noise above it, is not building
            # (below-ground points are MVS noise).
            sd = P @ plane[:3] + plane[3]
            sigma = ground_noise(sd, dist)
            band = max(dist, cfg.ground_noise_sigmas * sigma)
            ground_info.update(ground_noise_sigma=sigma, ground_band=band)
            keep = sd > band
            in_band = (sd > dist) & ~keep
    Pk, Ck = P[keep], C[keep]
    eps = cfg.eps_factor * spacing
    pk = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(Pk))
    labels = np.asarray(pk.cluster_dbscan(eps=eps, min_points=cfg.min_points, print_progress=False))
    valid = labels[labels >= 0]
    if len(valid) == 0:
        raise StageError(
            f"DBSCAN found no cluster in {source} (eps {eps:.4g} = {cfg.eps_factor} x spacing "
            f"{spacing:.4g}); raise building.eps_factor or lower building.min_points"
        )
    sizes = np.bincount(valid)
    order = np.argsort(-sizes)
    sel = labels == int(order[0])
    foot_info: dict = {}
    if plane is not None and cfg.footprint_filter:
        # The ground band's points take no part in clustering or in finding the footprint; those over
        # the footprint are the building's wall base and rejoin it (``GROUND_BAND``).
        n = len(Pk)
        Pk, Ck = np.concatenate([Pk, P[in_band]]), np.concatenate([Ck, C[in_band]])
        labels = np.r_[labels, np.full(int(in_band.sum()), GROUND_BAND)]
        uv, h = ground_frame(plane, Pk)
        sel, foot_info = footprint_filter(uv, h, labels, int(order[0]), cfg.footprint_cell_factor * spacing)
        foot_info["main_cluster_dropped"] = int(((labels == int(order[0])) & ~sel).sum())
        foot_info["other_clusters_added"] = int(((labels >= 0) & (labels != int(order[0])) & sel).sum())
        foot_info["ground_band_added"] = int(sel[n:].sum())
    Pb, Cb = Pk[sel], Ck[sel]
    vote_info: dict = {}
    if point_filter is not None and len(Pb):
        keep_v, vote_info = point_filter(Pb, spacing)
        if keep_v.sum() >= cfg.min_points:
            Pb, Cb = Pb[keep_v], Cb[keep_v]
        else:
            vote_info["ignored"] = (
                f"the vote kept only {int(keep_v.sum())} points; the geometry's building is kept"
            )
    n_smooth_dropped = 0
    if cfg.smooth_neighbors > 3 and len(Pb) > cfg.smooth_neighbors:
        Pb, keep_s = smooth_to_local_planes(
            Pb, cfg.smooth_neighbors, cfg.smooth_max_residual_factor * spacing
        )
        Cb = Cb[keep_s]
        n_smooth_dropped = int((~keep_s).sum())
    bmin, bmax = Pb.min(0), Pb.max(0)
    info = {
        "downsampled_points": len(P),
        "spacing_input": spacing0,
        "voxel": voxel,
        "spacing": spacing,
        "eps": float(eps),
        "ground_points_removed": int((~keep).sum()),
        "noise_points": int((labels < 0).sum()),
        "building_points": len(Pb),
        "building_fraction": float(sel.sum() / max(1, keep.sum())),
        "smoothing_dropped": n_smooth_dropped,
        "building_bbox": [bmin.tolist(), bmax.tolist()],
        "camera_up": up.tolist(),
        "camera_up_source": up_source,
        "ground_tilt_deg": round(float(np.degrees(np.arccos(np.clip(plane[:3] @ up, -1, 1)))), 2)
        if plane is not None
        else None,
        **ground_info,
        **foot_info,
        **({"semantic_vote": vote_info} if vote_info else {}),
    }
    return BuildingSegmentation(Pb, Cb, plane, float(eps), [int(x) for x in sizes[order]], info)


def extract_building(
    dense: DenseCloudArtifact,
    recon: ReconstructionArtifact,
    cfg: BuildingConfig,
    run: RunFolder,
    point_filter: PointFilter | None = None,
) -> BuildingCloudArtifact:
    """Largest DBSCAN cluster of the dense cloud after ground removal; writes ``OUT/dense/building.ply``.

    The pipeline's stage is ``priors.building_vote.extract_building``, which adds the photos' vote
    (``point_filter``) when ``cfg.semantic_model`` is set."""
    t0 = time.perf_counter()
    dense_ply = dense.path("dense") if "dense" in dense.files else run.dense_ply
    if not Path(dense_ply).is_file():
        raise InputError(f"dense cloud {dense_ply} is missing; run the dense stage first")
    P, C = read_ply_points(dense_ply)
    sfm_dir = recon.path("images").parent if "images" in recon.files else run.sfm_dir
    model = read_sparse_model(sfm_dir)
    centers = np.array([c.center for c in model.cameras.values()])
    rots = np.array([c.R for c in model.cameras.values()])
    seg = segment_building(
        P, C, centers, rots, cfg, source=f"dense cloud {dense_ply}", point_filter=point_filter
    )
    with atomic_file(run.building_ply) as tmp:
        write_ply(tmp, seg.points, seg.colors)
    plane = seg.ground_plane
    art = BuildingCloudArtifact(
        run_dir=str(run.root),
        n_points=len(seg.points),
        eps=seg.eps,
        n_clusters=len(seg.cluster_sizes),
        cluster_sizes=seg.cluster_sizes[:20],
        ground_plane=[float(x) for x in plane] if plane is not None else None,
    )
    art.add_file("building", run.building_ply)
    art.summary = seg.info
    art.wall_s = time.perf_counter() - t0
    return art
