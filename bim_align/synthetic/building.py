"""Procedural BIM of a partially built concrete frame, in a metric Z-up design frame.

The building is a grid of bays with an asymmetric footprint (L, T, U or notched rectangle, by
seed), slabs on columns, an off-centre stair/lift core that leads the frame by a storey, perimeter
walls with window openings on the lower storeys and an unfinished top storey. Every element is a
set of axis-aligned boxes (or one grid slab) so its corners are exact, well-defined features.
The design frame has the ground at z = 0 and the footprint in the positive quadrant; the BIM file
is written from it in BIM units and axes (``bim_frame``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

IFC_SLAB = "IfcSlab"
IFC_COLUMN = "IfcColumn"
IFC_WALL = "IfcWall"
IFC_STAIR = "IfcStair"


@dataclass
class Element:
    """One BIM element: its IFC class and its triangle mesh (design frame, metres)."""

    id: str
    ifc_class: str
    vertices: np.ndarray
    """[V,3] float64."""
    faces: np.ndarray
    """[F,3] int64, outward-facing (counter-clockwise seen from outside)."""
    corners: np.ndarray
    """[C,3] the element's true corner points (feature candidates), a subset of ``vertices``."""


@dataclass
class Building:
    elements: list[Element]
    footprint_cells: np.ndarray
    """[nx, ny] bool occupancy of the bay grid."""
    xs: np.ndarray
    """Grid line x positions (metres)."""
    ys: np.ndarray
    """Grid line y positions (metres)."""
    shape: str
    """Footprint family: L, T, U or notch."""
    n_levels: int
    """Complete slab levels (the ground slab included)."""
    storey_height: float
    core_cell: tuple[int, int]
    info: dict = field(default_factory=dict)

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(vertices [V,3], faces [F,3], face element index [F]) of all elements concatenated."""
        verts, faces, owner = [], [], []
        base = 0
        for k, e in enumerate(self.elements):
            verts.append(e.vertices)
            faces.append(e.faces + base)
            owner.append(np.full(len(e.faces), k, dtype=np.int64))
            base += len(e.vertices)
        return np.concatenate(verts), np.concatenate(faces), np.concatenate(owner)

    @property
    def height(self) -> float:
        return float(max(e.vertices[:, 2].max() for e in self.elements))


def _quad(
    p00: np.ndarray, p10: np.ndarray, p11: np.ndarray, p01: np.ndarray, outward: np.ndarray, base: int
) -> list[tuple[int, int, int]]:
    """Two triangles over the quad (vertex indices base..base+3), wound to face ``outward``."""
    n = np.cross(p10 - p00, p11 - p00)
    if float(n @ outward) >= 0:
        return [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    return [(base, base + 2, base + 1), (base, base + 3, base + 2)]


def box_mesh(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box [lo, hi] as 8 vertices (index i + 2j + 4k) and 12 outward triangles."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    v = np.array(
        [[(lo, hi)[i][0], (lo, hi)[j][1], (lo, hi)[k][2]] for k in (0, 1) for j in (0, 1) for i in (0, 1)]
    )
    f = np.array(
        [
            (0, 4, 6),
            (0, 6, 2),
            (1, 3, 7),
            (1, 7, 5),  # -x, +x
            (0, 1, 5),
            (0, 5, 4),
            (2, 6, 7),
            (2, 7, 3),  # -y, +y
            (0, 2, 3),
            (0, 3, 1),
            (4, 5, 7),
            (4, 7, 6),  # -z, +z
        ],
        dtype=np.int64,
    )
    return v, f


def beam_mesh(
    p0: np.ndarray, p1: np.ndarray, width: float, depth: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """A square-ish bar from ``p0`` to ``p1`` (tube, strut, brace): 8 vertices, 12 outward triangles.

    ``width`` is across the bar horizontally (or along x for a vertical bar), ``depth`` across
    the other way (default ``width``).
    """
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    a = p1 - p0
    a /= np.linalg.norm(a)
    ref = np.array([0.0, 0.0, 1.0]) if abs(a[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(ref, a)
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    hw, hd = 0.5 * width, 0.5 * (width if depth is None else depth)
    # Same vertex order as box_mesh (i along u, j along w, k along the bar), so its faces apply.
    v = np.array(
        [
            (p0, p1)[k] + (2 * i - 1) * hw * u + (2 * j - 1) * hd * w
            for k in (0, 1)
            for j in (0, 1)
            for i in (0, 1)
        ]
    )
    _, f = box_mesh(np.zeros(3), np.ones(3))
    # (u, w, a) is right-handed like (x, y, z), so box_mesh's outward winding carries over.
    return v, f


def boxes_element(eid: str, ifc_class: str, boxes: list[tuple[np.ndarray, np.ndarray]]) -> Element:
    """An element made of several boxes (a stair flight, a wall with an opening)."""
    vs, fs, base = [], [], 0
    for lo, hi in boxes:
        v, f = box_mesh(lo, hi)
        vs.append(v)
        fs.append(f + base)
        base += 8
    v = np.concatenate(vs)
    return Element(eid, ifc_class, v, np.concatenate(fs), v.copy())


def grid_slab(eid: str, cells: np.ndarray, xs: np.ndarray, ys: np.ndarray, z0: float, z1: float) -> Element:
    """A slab over the occupied bay cells: one closed mesh, corners only where its outline turns."""
    nx, ny = cells.shape
    verts: list[np.ndarray] = []
    tris: list[tuple[int, int, int]] = []

    def add_quad(p00, p10, p11, p01, outward):
        base = len(verts)
        verts.extend([p00, p10, p11, p01])
        tris.extend(_quad(p00, p10, p11, p01, np.asarray(outward, float), base))

    P = lambda i, j, z: np.array([xs[i], ys[j], z], dtype=np.float64)
    occ = lambda i, j: 0 <= i < nx and 0 <= j < ny and bool(cells[i, j])
    for i in range(nx):
        for j in range(ny):
            if not cells[i, j]:
                continue
            add_quad(P(i, j, z1), P(i + 1, j, z1), P(i + 1, j + 1, z1), P(i, j + 1, z1), (0, 0, 1))
            add_quad(P(i, j, z0), P(i + 1, j, z0), P(i + 1, j + 1, z0), P(i, j + 1, z0), (0, 0, -1))
            if not occ(i - 1, j):
                add_quad(P(i, j, z0), P(i, j + 1, z0), P(i, j + 1, z1), P(i, j, z1), (-1, 0, 0))
            if not occ(i + 1, j):
                add_quad(
                    P(i + 1, j, z0), P(i + 1, j + 1, z0), P(i + 1, j + 1, z1), P(i + 1, j, z1), (1, 0, 0)
                )
            if not occ(i, j - 1):
                add_quad(P(i, j, z0), P(i + 1, j, z0), P(i + 1, j, z1), P(i, j, z1), (0, -1, 0))
            if not occ(i, j + 1):
                add_quad(
                    P(i, j + 1, z0), P(i + 1, j + 1, z0), P(i + 1, j + 1, z1), P(i, j + 1, z1), (0, 1, 0)
                )
    v = np.array(verts)
    # Outline corners: grid nodes where the occupancy of the four surrounding cells is not a
    # straight edge (1 or 3 occupied, or 2 diagonal); mid-edge nodes are not visible features.
    corners = []
    for i in range(nx + 1):
        for j in range(ny + 1):
            q = [occ(i - 1, j - 1), occ(i, j - 1), occ(i - 1, j), occ(i, j)]
            s = sum(q)
            if s in (1, 3) or (s == 2 and q[0] == q[3]):
                corners += [P(i, j, z0), P(i, j, z1)]
    return Element(eid, IFC_SLAB, v, np.array(tris, dtype=np.int64), np.array(corners).reshape(-1, 3))


def _footprint(rng: np.random.Generator, nx: int, ny: int) -> tuple[np.ndarray, str]:
    cells = np.ones((nx, ny), dtype=bool)
    shape = ["L", "T", "U", "notch"][int(rng.integers(4))]
    if shape == "L":
        ax = int(rng.integers(max(2, nx // 2), nx))
        ay = int(rng.integers(1, ny - 1)) if ny > 2 else 1
        cells[ax:, ay:] = False
    elif shape == "T":
        ay = int(rng.integers(1, ny - 1)) if ny > 2 else 1
        a1 = int(rng.integers(1, max(2, nx // 2)))
        a2 = int(rng.integers(a1 + 1, nx))
        cells[:a1, ay:] = False
        cells[a2:, ay:] = False
    elif shape == "U":
        ay = int(rng.integers(1, ny - 1)) if ny > 2 else 1
        a1 = int(rng.integers(1, nx - 2))
        a2 = int(rng.integers(a1 + 1, nx - 1))
        cells[a1:a2, ay:] = False
    else:
        cells[nx - 1, 0] = False
        cells[0, ny - 1] = bool(rng.integers(2))
    return cells, shape


def generate_building(rng: np.random.Generator) -> Building:
    """A seeded, asymmetric, partially built concrete frame (design frame, metres, Z-up)."""
    nx = int(rng.integers(4, 7))
    ny = int(rng.integers(3, 5))
    # Bay widths vary so the grid itself is not symmetric; total extent 20-40 m per axis.
    wx = rng.uniform(4.5, 7.5, nx)
    wx *= min(1.0, 40.0 / wx.sum())
    wy = rng.uniform(4.5, 7.5, ny)
    wy *= min(1.0, 30.0 / wy.sum())
    xs = np.concatenate([[0.0], np.cumsum(wx)])
    ys = np.concatenate([[0.0], np.cumsum(wy)])
    cells, shape = _footprint(rng, nx, ny)

    n_levels = int(rng.integers(3, 6))  # complete slab levels, ground slab included
    h = float(rng.uniform(3.0, 3.6))  # storey height
    t_slab = 0.25
    col = float(rng.uniform(0.4, 0.55))  # column width
    wall_t = 0.2

    # The core sits in an occupied cell away from the footprint centroid (breaks symmetry).
    occ_idx = np.argwhere(cells)
    centroid = occ_idx.mean(axis=0)
    d = np.linalg.norm(occ_idx - centroid, axis=1)
    far = occ_idx[d >= np.median(d)]
    ci, cj = (int(v) for v in far[int(rng.integers(len(far)))])

    elements: list[Element] = []
    counter = [0]

    def eid() -> str:
        counter[0] += 1
        return f"E{counter[0]:04d}"

    def node_used(c: np.ndarray, i: int, j: int) -> bool:
        return any(0 <= a < nx and 0 <= b < ny and c[a, b] for a in (i - 1, i) for b in (j - 1, j))

    # Partial top slab: a contiguous band of cells (sometimes none yet).
    top_cells = cells.copy()
    cut = int(rng.integers(0, nx))
    top_cells[cut:, :] = False
    top_cells[ci, cj] = False

    slab_levels = []
    for lev in range(n_levels + 1):
        c = cells.copy() if lev < n_levels else top_cells
        if lev > 0:
            c[ci, cj] = False  # the core shaft is open through the upper slabs
        slab_levels.append(c)
        if c.any():
            z0 = lev * h
            elements.append(grid_slab(eid(), c, xs, ys, z0, z0 + t_slab))

    # Columns between consecutive slabs; on the unfinished storey only some are up.
    for s in range(n_levels):
        z0, z1 = s * h + t_slab, (s + 1) * h
        for i in range(nx + 1):
            for j in range(ny + 1):
                if not node_used(cells, i, j):
                    continue
                if s == n_levels - 1 and not node_used(top_cells, i, j) and rng.random() < 0.5:
                    continue
                lo = np.array([xs[i] - col / 2, ys[j] - col / 2, z0])
                hi = np.array([xs[i] + col / 2, ys[j] + col / 2, z1])
                elements.append(boxes_element(eid(), IFC_COLUMN, [(lo, hi)]))

    # Perimeter walls with window openings on the lower storeys.
    n_wall_storeys = int(rng.integers(1, max(2, n_levels - 1)))
    for s in range(n_wall_storeys):
        z0, z1 = s * h + t_slab, (s + 1) * h
        for i in range(nx):
            for j in range(ny):
                if not cells[i, j]:
                    continue
                for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    a, b = i + di, j + dj
                    if 0 <= a < nx and 0 <= b < ny and cells[a, b]:
                        continue
                    if rng.random() > 0.6:
                        continue
                    if di != 0:
                        x = xs[i] if di < 0 else xs[i + 1]
                        lo_xy = np.array([x - wall_t / 2, ys[j] + col / 2])
                        hi_xy = np.array([x + wall_t / 2, ys[j + 1] - col / 2])
                        along = 1
                    else:
                        y = ys[j] if dj < 0 else ys[j + 1]
                        lo_xy = np.array([xs[i] + col / 2, y - wall_t / 2])
                        hi_xy = np.array([xs[i + 1] - col / 2, y + wall_t / 2])
                        along = 0
                    boxes = []
                    if rng.random() < 0.7:
                        # Window: spandrel, lintel and two piers around the opening.
                        length = hi_xy[along] - lo_xy[along]
                        w0 = lo_xy[along] + length * rng.uniform(0.2, 0.35)
                        w1 = lo_xy[along] + length * rng.uniform(0.65, 0.8)
                        zs, zl = z0 + rng.uniform(0.8, 1.0), z1 - rng.uniform(0.4, 0.6)
                        boxes.append((np.r_[lo_xy, z0], np.r_[hi_xy, zs]))
                        boxes.append((np.r_[lo_xy, zl], np.r_[hi_xy, z1]))
                        p_hi = hi_xy.copy()
                        p_hi[along] = w0
                        boxes.append((np.r_[lo_xy, zs], np.r_[p_hi, zl]))
                        p_lo = lo_xy.copy()
                        p_lo[along] = w1
                        boxes.append((np.r_[p_lo, zs], np.r_[hi_xy, zl]))
                    else:
                        boxes.append((np.r_[lo_xy, z0], np.r_[hi_xy, z1]))
                    elements.append(boxes_element(eid(), IFC_WALL, boxes))

    # Core walls (one storey ahead of the frame) with a door per storey, and a stair flight inside.
    inset = col / 2 + 0.1
    cx0, cx1 = xs[ci] + inset, xs[ci + 1] - inset
    cy0, cy1 = ys[cj] + inset, ys[cj + 1] - inset
    door_side = int(rng.integers(4))
    for s in range(n_levels + 1):
        z0, z1 = s * h + t_slab, (s + 1) * h
        walls = [  # (lo, hi, along axis)
            (np.array([cx0, cy0, z0]), np.array([cx0 + wall_t, cy1, z1]), 1),
            (np.array([cx1 - wall_t, cy0, z0]), np.array([cx1, cy1, z1]), 1),
            (np.array([cx0 + wall_t, cy0, z0]), np.array([cx1 - wall_t, cy0 + wall_t, z1]), 0),
            (np.array([cx0 + wall_t, cy1 - wall_t, z0]), np.array([cx1 - wall_t, cy1, z1]), 0),
        ]
        for w, (lo, hi, along) in enumerate(walls):
            if w == door_side:
                m = 0.5 * (lo[along] + hi[along])
                d0, d1 = m - 0.5, m + 0.5
                zt = z0 + 2.1
                a_hi = hi.copy()
                a_hi[along] = d0
                b_lo = lo.copy()
                b_lo[along] = d1
                l_lo = lo.copy()
                l_lo[along] = d0
                l_lo[2] = zt
                l_hi = hi.copy()
                l_hi[along] = d1
                boxes = [(lo, a_hi), (b_lo, hi), (l_lo, l_hi)]
            else:
                boxes = [(lo, hi)]
            elements.append(boxes_element(eid(), IFC_WALL, boxes))
        if s < n_levels:
            n_steps = 12
            rise = (h) / n_steps
            ix0, ix1 = cx0 + wall_t, cx1 - wall_t
            iy0, iy1 = cy0 + wall_t, cy1 - wall_t
            run = (ix1 - ix0) / n_steps
            half = 0.5 * (iy0 + iy1)
            y0, y1 = (iy0, half) if s % 2 == 0 else (half, iy1)
            steps = []
            for k in range(n_steps):
                x_a = ix0 + k * run if s % 2 == 0 else ix1 - (k + 1) * run
                zb = s * h + t_slab + (k + 1) * rise
                steps.append((np.array([x_a, y0, zb - rise]), np.array([x_a + run, y1, zb])))
            elements.append(boxes_element(eid(), IFC_STAIR, steps))

    info = {
        "n_bays": [nx, ny],
        "extent_m": [float(xs[-1]), float(ys[-1])],
        "shape": shape,
        "n_levels": n_levels,
        "storey_height_m": h,
        "core_cell": [ci, cj],
    }
    return Building(elements, cells, xs, ys, shape, n_levels, h, (ci, cj), info)
