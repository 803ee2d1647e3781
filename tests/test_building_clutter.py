"""Building extraction on a cluttered site: a facade behind a scaffold is kept, the scaffold and a
container standing against the building are not (issue 14)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from bim_align.geometry import look_at
from bim_align.reconstruct.building import footprint_filter, ground_frame, segment_building
from bim_align.reconstruct.config import BuildingConfig

SP = 0.1  # sampling of every surface, metres


def _grid(a0, a1, b0, b1) -> np.ndarray:
    A, B = np.meshgrid(np.arange(a0, a1, SP), np.arange(b0, b1, SP))
    return np.c_[A.ravel(), B.ravel()]


def _line(p0, p1) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(2, int(np.linalg.norm(p1 - p0) / SP) + 1)
    return p0 + np.linspace(0, 1, n)[:, None] * (p1 - p0)


def cluttered_site():
    """Ground; an 8 x 6 x 6 m building whose flat roof is textureless (no points but a parapet rim);
    a scaffold of thin tubes 0.6-1.65 m in front of its y=-3 facade, tied to it; a 2.6 m container
    against its x=4 facade. Returns (points, labels 0 ground / 1 building / 2 scaffold / 3 container,
    camera centres, camera rotations)."""
    rng = np.random.default_rng(0)
    g = _grid(-12, 12, -12, 12)
    ground = np.c_[g, rng.normal(0, 0.005, len(g))]
    walls = []
    for y in (-3.0, 3.0):
        w = _grid(-4, 4, 0.05, 6.0)
        walls.append(np.c_[w[:, 0], np.full(len(w), y), w[:, 1]])
    for x in (-4.0, 4.0):
        w = _grid(-3, 3, 0.05, 6.0)
        walls.append(np.c_[np.full(len(w), x), w[:, 0], w[:, 1]])
    rim = np.concatenate(walls)
    rim = rim[rim[:, 2] > 5.7]
    building = np.concatenate(walls + [rim + [0, 0, 0.3]])  # parapet 0.3 m above the wall tops
    tubes = []
    for off in (0.6, 1.65):
        y = -3.0 - off
        for x in np.arange(-4.8, 4.81, 2.4):
            tubes.append(_line([x, y, 0.05], [x, y, 7.0]))  # standards
        for z in (2.0, 4.0, 6.0):
            tubes.append(_line([-4.8, y, z], [4.8, y, z]))  # ledgers
    for x in np.arange(-4.8, 4.81, 2.4):
        for z in (2.0, 4.0, 6.0):
            tubes.append(_line([x, -3.0, z], [x, -4.65, z]))  # transoms, tied to the wall
    scaffold = np.concatenate(tubes)
    c_lo, c_hi = np.array([4.0, -1.2, 0.0]), np.array([10.0, 1.2, 2.6])
    top = _grid(c_lo[0], c_hi[0], c_lo[1], c_hi[1])
    side = _grid(c_lo[0], c_hi[0], 0.05, c_hi[2])
    end = _grid(c_lo[1], c_hi[1], 0.05, c_hi[2])
    container = np.concatenate(
        [
            np.c_[top, np.full(len(top), c_hi[2])],
            np.c_[side[:, 0], np.full(len(side), c_lo[1]), side[:, 1]],
            np.c_[side[:, 0], np.full(len(side), c_hi[1]), side[:, 1]],
            np.c_[np.full(len(end), c_hi[0]), end],
        ]
    )
    P = np.concatenate([ground, building, scaffold, container])
    P = P + rng.normal(0, 0.01, P.shape)
    lab = np.repeat([0, 1, 2, 3], [len(ground), len(building), len(scaffold), len(container)])
    centers, rots = [], []
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        c = np.array([20 * np.cos(a), 20 * np.sin(a), 14.0])
        centers.append(c)
        rots.append(look_at(c, np.zeros(3))[:3, :3])
    return P, lab, np.array(centers), np.array(rots)


def test_wall_kept_scaffold_and_container_dropped():
    P, lab, centers, rots = cluttered_site()
    seg = segment_building(
        P, np.full((len(P), 3), 128, np.uint8), centers, rots, BuildingConfig(smooth_neighbors=0)
    )
    _, i = cKDTree(P).query(seg.points, k=1)
    got = lab[i]
    n_kept = {k: int((got == k).sum()) for k in range(4)}
    # DBSCAN alone keeps both: the scaffold is tied to the facade and the container touches it.
    assert seg.info["main_cluster_dropped"] > 0
    assert (got == 1).mean() > 0.97, n_kept
    assert n_kept[2] < 0.1 * (lab == 2).sum(), n_kept
    assert n_kept[3] < 0.1 * (lab == 3).sum(), n_kept
    # the facade behind the scaffold is kept, as are the other walls
    facade = P[(lab == 1) & (np.abs(P[:, 1] + 3.0) < 0.05)]
    d, _ = cKDTree(seg.points).query(facade, k=1)
    assert (d < 2 * SP).mean() > 0.95
    bld = P[lab == 1]
    d, _ = cKDTree(seg.points).query(bld, k=1)
    assert (d < 2 * SP).mean() > 0.95


def test_footprint_fills_a_textureless_roof_and_rejoins_a_split_facade():
    """A facade piece in its own cluster rejoins the building; the roof interior (no points) is footprint."""
    P, lab, _, _ = cluttered_site()
    keep = lab == 1
    B = P[keep]
    labels = np.zeros(len(B), np.int64)
    piece = (np.abs(B[:, 0] - 4.0) < 0.05) & (B[:, 2] < 3.0)  # lower half of one facade, split off
    labels[piece] = 1
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    uv, h = ground_frame(plane, B)
    sel, info = footprint_filter(uv, h, labels, 0, 2 * SP)
    assert sel[piece].all()
    assert info["footprint_cells"] > 0.8 * (8 * 6) / (2 * SP) ** 2  # the whole 8 x 6 m footprint


def test_roof_cells_drop_a_narrow_fringe_over_the_roof_and_keep_a_wide_step():
    """Top-view cells: a flat roof (lowest point 10 m), a scaffold's top rising over the parapet along one
    side (3 cells wide, lowest point 11.5 m) and a stair core on the roof (8 x 8 cells, 12 m)."""
    from bim_align.reconstruct.building import roof_cells

    H, cell, cut, top = 12.0, 0.25, 6.0, 15.0
    hmin = np.full((40, 40), np.inf)
    hmax = np.full((40, 40), -np.inf)
    hmin[5:35, 5:35], hmax[5:35, 5:35] = 10.0, 10.3
    hmin[2:5, 5:35], hmax[2:5, 5:35] = 11.5, 12.4  # fringe outside the wall line y = 5
    hmin[15:23, 15:23], hmax[15:23, 15:23] = 12.0, 12.2  # core
    roof = roof_cells(hmin, hmax, cut, top, H, cell)
    assert roof[5:35, 5:35].all()  # the roof and the core on it
    assert not roof[2:5].any()  # the fringe
    # Without the step rule the fringe would be roof (what the closing then joined to the footprint).
    assert (np.isfinite(hmin) & (hmin > cut) & (hmax <= top))[2:5, 5:35].all()
