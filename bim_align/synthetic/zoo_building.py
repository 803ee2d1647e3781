"""Buildings of the site zoo: concrete frames with full flat roofs, masonry, steel frames.

Unlike ``building.py`` (one family), each element here also says whether it is in the BIM and
whether it stands on site: floors not built yet are BIM-only, a basement or foundations are BIM
elements below ground (never in the rendered scene), and a facade-only BIM holds only the elements
of one or two facades of a whole building. Footprints may be nearly symmetric (near-square, U, T),
so only small details tell their 90/180-degree twins apart.
The design frame is ``building.py``'s: metres, Z-up, ground at z = 0, footprint in x, y >= 0.
Facade sides are numbered by the footprint box side they lie on: 0 = -y, 1 = +x, 2 = +y, 3 = -x.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from bim_align.synthetic.building import (
    IFC_COLUMN,
    IFC_SLAB,
    IFC_WALL,
    Building,
    Element,
    beam_mesh,
    boxes_element,
    grid_slab,
)

IFC_BEAM = "IfcBeam"
IFC_MEMBER = "IfcMember"
IFC_WINDOW = "IfcWindow"
IFC_PLATE = "IfcPlate"
IFC_FOOTING = "IfcFooting"
IFC_PILE = "IfcPile"

SIDE_NORMALS = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])


@dataclass
class ZooElement:
    element: Element
    role: str
    """structure | roof (both standing) | unbuilt (BIM only, not built yet) | basement | foundation (BIM only, below ground)."""
    in_bim: bool
    in_scene: bool
    """Stands on site and is rendered (a basement is built but below ground: not rendered)."""
    material: str
    """Texture atlas of its faces."""
    top_material: str | None = None
    """Atlas of its upward faces (a roof slab's textureless top), else ``material``."""
    side: int | None = None
    """Facade side it belongs to (perimeter walls, windows, cladding, parapets)."""


@dataclass
class Run:
    """A straight stretch of the footprint outline on one box side."""

    side: int
    a0: float
    a1: float
    """Extent along the side (x for sides 0/2, y for sides 1/3)."""
    c: float
    """The side's fixed coordinate (y for sides 0/2, x for 1/3)."""

    @property
    def length(self) -> float:
        return self.a1 - self.a0

    def point(self, a: float, offset: float) -> np.ndarray:
        """Design-frame (x, y) at ``a`` along the run, ``offset`` metres outward."""
        n = SIDE_NORMALS[self.side]
        p = np.array([a, self.c]) if self.side in (0, 2) else np.array([self.c, a])
        return p + offset * n


@dataclass
class BuildingSpec:
    structure: str
    """concrete | masonry | steel."""
    shape: str
    """rect | square | L | U | T."""
    near_symmetric: bool
    n_levels: int
    """Storeys in the BIM (above ground)."""
    n_built: int
    """Storeys standing (<= n_levels); the rest of the BIM is not built yet."""
    below: str = "none"
    """none | basement | foundations (BIM-only, below ground)."""
    facade_sides: tuple[int, ...] = ()
    """Non-empty: the BIM holds only these facades."""


@dataclass
class ZooBuilding:
    elements: list[ZooElement]
    cells: np.ndarray
    xs: np.ndarray
    ys: np.ndarray
    spec: BuildingSpec
    storey_height: float
    info: dict = field(default_factory=dict)

    def as_building(self, which: list[int] | None = None) -> Building:
        """A ``Building`` over the given element indices (all by default), for mesh()/deviations."""
        idx = range(len(self.elements)) if which is None else which
        return Building(
            [self.elements[k].element for k in idx],
            self.cells,
            self.xs,
            self.ys,
            self.spec.shape,
            self.spec.n_levels,
            self.storey_height,
            (0, 0),
            dict(self.info),
        )

    @property
    def built_height(self) -> float:
        return float(max(e.element.vertices[:, 2].max() for e in self.elements if e.in_scene))

    def runs(self) -> list[Run]:
        """The longest straight outline stretch on each of the four box sides."""
        nx, ny = self.cells.shape
        xs, ys = self.xs, self.ys
        out = []
        for side in range(4):
            if side in (0, 2):
                j = 0 if side == 0 else ny - 1
                occ = self.cells[:, j]
                edges, c = [(xs[i], xs[i + 1]) for i in range(nx) if occ[i]], ys[0] if side == 0 else ys[-1]
            else:
                i = nx - 1 if side == 1 else 0
                occ = self.cells[i, :]
                edges, c = [(ys[j], ys[j + 1]) for j in range(ny) if occ[j]], xs[-1] if side == 1 else xs[0]
            runs: list[list[float]] = []
            for a0, a1 in edges:
                if runs and abs(runs[-1][1] - a0) < 1e-9:
                    runs[-1][1] = a1
                else:
                    runs.append([a0, a1])
            a0, a1 = max(runs, key=lambda r: r[1] - r[0])
            out.append(Run(side, float(a0), float(a1), float(c)))
        return out


def _widths(
    rng: np.random.Generator, n: int, lo: float, hi: float, symmetric: bool, cap: float
) -> np.ndarray:
    if symmetric:
        half = rng.uniform(lo, hi, (n + 1) // 2)
        w = np.concatenate([half, half[: n // 2][::-1]])
        w = w + rng.normal(0, 0.03, n)  # near, not exactly, symmetric
    else:
        w = rng.uniform(lo, hi, n)
    return w * min(1.0, cap / w.sum())


def _grid(rng: np.random.Generator, shape: str, near_sym: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xs, ys, cells) of the bay grid for a footprint family."""
    if shape == "square":
        n = int(rng.integers(4, 6))
        w = float(rng.uniform(5.5, 6.8))
        wx = w + rng.normal(0, 0.03, n)
        wy = w * rng.uniform(1.0, 1.04) + rng.normal(0, 0.03, n)  # aspect within a few per cent
        cells = np.ones((n, n), bool)
    elif shape in ("U", "T"):
        nx, ny = 5, int(rng.integers(3, 5))
        wx = _widths(rng, nx, 4.8, 7.0, near_sym, 34.0)
        wy = _widths(rng, ny, 4.8, 7.0, False, 28.0)
        cells = np.ones((nx, ny), bool)
        cut = int(rng.integers(1, ny - 1)) if ny > 2 else 1
        if shape == "U":
            cells[1 : nx - 1, cut:] = False  # courtyard open on +y
            if not near_sym:
                cells[nx - 1, ny - 1] = bool(rng.integers(2))  # one wing may stop a bay short
        else:
            cells[:1, cut:] = False
            cells[nx - 1 :, cut:] = False  # the stem on +y, the bar along -y
    elif shape == "L":
        nx, ny = int(rng.integers(4, 6)), int(rng.integers(3, 5))
        wx = _widths(rng, nx, 4.5, 7.5, False, 36.0)
        wy = _widths(rng, ny, 4.5, 7.5, False, 28.0)
        cells = np.ones((nx, ny), bool)
        cells[int(rng.integers(2, nx)) :, int(rng.integers(1, ny - 1)) :] = False
    else:  # rect
        nx, ny = int(rng.integers(4, 7)), int(rng.integers(3, 5))
        wx = _widths(rng, nx, 4.5, 7.5, False, 38.0)
        wy = _widths(rng, ny, 4.5, 7.5, False, 28.0)
        cells = np.ones((nx, ny), bool)
    xs = np.concatenate([[0.0], np.cumsum(wx)])
    ys = np.concatenate([[0.0], np.cumsum(wy)])
    return xs, ys, cells


def _perimeter_edges(cells: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Yield (i, j, di, dj, lo_xy on the grid line, hi_xy, along axis, side or None) for outline edges."""
    nx, ny = cells.shape
    for i in range(nx):
        for j in range(ny):
            if not cells[i, j]:
                continue
            for di, dj in ((0, -1), (1, 0), (0, 1), (-1, 0)):
                a, b = i + di, j + dj
                if 0 <= a < nx and 0 <= b < ny and cells[a, b]:
                    continue
                if di != 0:
                    x = xs[i] if di < 0 else xs[i + 1]
                    lo, hi, along = np.array([x, ys[j]]), np.array([x, ys[j + 1]]), 1
                    side = 3 if (di < 0 and i == 0) else 1 if (di > 0 and i == nx - 1) else None
                else:
                    y = ys[j] if dj < 0 else ys[j + 1]
                    lo, hi, along = np.array([xs[i], y]), np.array([xs[i + 1], y]), 0
                    side = 0 if (dj < 0 and j == 0) else 2 if (dj > 0 and j == ny - 1) else None
                yield i, j, di, dj, lo, hi, along, side


def _wall_boxes(
    lo_xy: np.ndarray,
    hi_xy: np.ndarray,
    along: int,
    z0: float,
    z1: float,
    openings: list[tuple[float, float, float, float]],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Boxes of a wall [lo_xy, hi_xy] x [z0, z1] with rectangular openings (a0, a1, zb, zt) along it."""
    boxes = []
    cur = lo_xy[along]
    for a0, a1, zb, zt in sorted(openings):
        if a0 > cur + 1e-6:
            lo, hi = lo_xy.copy(), hi_xy.copy()
            lo[along], hi[along] = cur, a0
            boxes.append((np.r_[lo, z0], np.r_[hi, z1]))
        lo, hi = lo_xy.copy(), hi_xy.copy()
        lo[along], hi[along] = a0, a1
        if zb > z0 + 1e-6:
            boxes.append((np.r_[lo, z0], np.r_[hi, zb]))
        if zt < z1 - 1e-6:
            boxes.append((np.r_[lo, zt], np.r_[hi, z1]))
        cur = a1
    if hi_xy[along] > cur + 1e-6:
        lo = lo_xy.copy()
        lo[along] = cur
        boxes.append((np.r_[lo, z0], np.r_[hi_xy, z1]))
    return boxes


class _Elements:
    """Collects ZooElements with sequential ids."""

    def __init__(self) -> None:
        self.items: list[ZooElement] = []

    def add(
        self,
        e: Element,
        role: str,
        in_bim: bool,
        in_scene: bool,
        material: str,
        top_material: str | None = None,
        side: int | None = None,
    ) -> None:
        e.id = f"E{len(self.items) + 1:04d}"
        self.items.append(ZooElement(e, role, in_bim, in_scene, material, top_material, side))

    def boxes(self, ifc: str, boxes, role, in_bim, in_scene, material, top=None, side=None) -> None:
        if boxes:
            self.add(boxes_element("", ifc, boxes), role, in_bim, in_scene, material, top, side)

    def bar(self, ifc: str, p0, p1, w: float, d: float | None, role, in_bim, in_scene, material) -> None:
        v, f = beam_mesh(np.asarray(p0, float), np.asarray(p1, float), w, d)
        self.add(Element("", ifc, v, f, v.copy()), role, in_bim, in_scene, material)


def _storey_state(spec: BuildingSpec, storey: int) -> tuple[str, bool]:
    """(role, in_scene) of the elements of a storey (0 = ground floor)."""
    return ("structure", True) if storey < spec.n_built else ("unbuilt", False)


def _windows_along(
    rng: np.random.Generator, a0: float, a1: float, per_bay: int, w: float
) -> list[tuple[float, float]]:
    length = a1 - a0
    centres = a0 + length * (np.arange(per_bay) + 0.5) / per_bay + rng.normal(0, 0.04, per_bay)
    return [(c - w / 2, c + w / 2) for c in centres]


def _concrete_or_masonry(
    rng: np.random.Generator, spec: BuildingSpec, E: _Elements, xs, ys, cells, h: float
) -> None:
    masonry = spec.structure == "masonry"
    t_slab = 0.25
    nx, ny = cells.shape
    n = spec.n_levels
    wall_mat = "masonry" if masonry else "building"
    col = float(rng.uniform(0.4, 0.55))
    wall_t = 0.36 if masonry else 0.2
    roof_built = spec.n_built == n
    roof_role = "roof" if roof_built else "unbuilt"

    def node_used(i: int, j: int) -> bool:
        return any(0 <= a < nx and 0 <= b < ny and cells[a, b] for a in (i - 1, i) for b in (j - 1, j))

    for lev in range(n + 1):  # full slabs on every level, the roof included
        in_scene = lev <= spec.n_built
        role = ("roof" if lev == n else "structure") if in_scene else "unbuilt"
        top = "roof" if (lev == n and roof_built) else None
        E.add(grid_slab("", cells, xs, ys, lev * h, lev * h + t_slab), role, True, in_scene, "building", top)

    # Columns (a masonry building has none on its perimeter: the walls carry the slabs).
    for s in range(n):
        role, in_scene = _storey_state(spec, s)
        starter = s == spec.n_built  # the storey being started: some columns already up
        z0, z1 = s * h + t_slab, (s + 1) * h
        for i in range(nx + 1):
            for j in range(ny + 1):
                if not node_used(i, j):
                    continue
                interior = (
                    0 < i < nx and 0 < j < ny and all(cells[a, b] for a in (i - 1, i) for b in (j - 1, j))
                )
                if masonry and not interior:
                    continue
                up = in_scene or (starter and rng.random() < 0.4)
                lo = np.array([xs[i] - col / 2, ys[j] - col / 2, z0])
                hi = np.array([xs[i] + col / 2, ys[j] + col / 2, z1])
                E.boxes(IFC_COLUMN, [(lo, hi)], "structure" if up else role, True, up, "building")

    # Perimeter walls: masonry everywhere with regular windows; concrete infill on most bays.
    win_w, win_h, sill = (1.2, 1.5, 0.9) if masonry else (float(rng.uniform(1.4, 2.4)), 1.6, 0.9)
    door_side = int(rng.integers(4))
    door_done = False
    for s in range(n):
        role, in_scene = _storey_state(spec, s)
        z0, z1 = s * h + t_slab, (s + 1) * h
        for i, j, di, dj, lo, hi, along, side in _perimeter_edges(cells, xs, ys):
            if not masonry and rng.random() > 0.8:
                continue  # an open bay of the frame
            inward = -np.array([di, dj], float)
            # Wall outer face on the grid line (masonry) or centred on it (infill).
            shift = inward * (wall_t / 2 if masonry else 0.0)
            lo_w, hi_w = lo + shift, hi + shift
            lo_w, hi_w = (
                np.minimum(lo_w, hi_w) - np.abs(inward) * wall_t / 2,
                np.maximum(lo_w, hi_w) + np.abs(inward) * wall_t / 2,
            )
            inset = 0.0 if masonry else col / 2
            lo_w[along] += inset
            hi_w[along] -= inset
            bay = hi_w[along] - lo_w[along]
            per_bay = 1 if bay < 5.0 else 2
            ops = []
            if masonry or rng.random() < 0.8:
                ops = [
                    (a0, a1, z0 + sill, z0 + sill + win_h)
                    for a0, a1 in _windows_along(rng, lo_w[along], hi_w[along], per_bay, win_w)
                ]
            if s == 0 and side == door_side and not door_done:
                m = 0.5 * (lo_w[along] + hi_w[along])
                ops = [(m - 1.1, m + 1.1, z0, z0 + 2.4)]
                door_done = True
            E.boxes(
                IFC_WALL,
                _wall_boxes(lo_w, hi_w, along, z0, z1, ops),
                role,
                True,
                in_scene,
                wall_mat,
                None,
                side,
            )
            # Glazing set back in each opening (the BIM's windows).
            for a0, a1, zb, zt in ops:
                g_lo, g_hi = lo_w.copy(), hi_w.copy()
                g_lo[along], g_hi[along] = a0, a1
                mid = 0.5 * (g_lo + g_hi)
                ax = 1 - along
                g_lo[ax], g_hi[ax] = mid[ax] - 0.02, mid[ax] + 0.02
                E.boxes(
                    IFC_WINDOW,
                    [(np.r_[g_lo, zb], np.r_[g_hi, zt])],
                    role,
                    True,
                    in_scene,
                    "glass",
                    None,
                    side,
                )

    # Parapet around the roof, and a stair/lift overrun off the centre (breaks near-symmetry).
    zr = n * h + t_slab
    par_h = float(rng.uniform(0.8, 1.1))
    for i, j, di, dj, lo, hi, along, side in _perimeter_edges(cells, xs, ys):
        inward = -np.array([di, dj], float)
        lo_p = np.minimum(lo, hi) + np.minimum(inward, 0) * 0.25
        hi_p = np.maximum(lo, hi) + np.maximum(inward, 0) * 0.25
        E.boxes(
            IFC_WALL,
            [(np.r_[lo_p, zr], np.r_[hi_p, zr + par_h])],
            roof_role,
            True,
            roof_built,
            wall_mat,
            None,
            side,
        )
    occ = np.argwhere(cells)
    c = occ.mean(axis=0)
    d = np.linalg.norm(occ - c, axis=1)
    cand = occ[(d > 0.4) & (d <= np.median(d) + 1e-9)] if (d > 0.4).any() else occ
    ci, cj = (int(v) for v in cand[int(rng.integers(len(cand)))])
    ox0, ox1 = xs[ci] + 0.6, xs[ci] + 0.6 + min(4.0, xs[ci + 1] - xs[ci] - 1.2)
    oy0, oy1 = ys[cj] + 0.6, ys[cj] + 0.6 + min(3.0, ys[cj + 1] - ys[cj] - 1.2)
    E.boxes(
        IFC_WALL,
        [(np.array([ox0, oy0, zr]), np.array([ox1, oy1, zr + 3.0]))],
        roof_role,
        True,
        roof_built,
        "building",
        "roof",
    )


def _steel(rng: np.random.Generator, spec: BuildingSpec, E: _Elements, xs, ys, cells, h: float) -> None:
    nx, ny = cells.shape
    n = spec.n_levels
    t_deck = 0.15
    col, beam_w, beam_d = 0.32, 0.22, 0.45
    roof_built = spec.n_built == n
    roof_role = "roof" if roof_built else "unbuilt"
    n_clad = max(1, spec.n_built - 1 - int(rng.integers(0, 2)))  # lower storeys clad, upper ones open frame

    def node_used(i: int, j: int) -> bool:
        return any(0 <= a < nx and 0 <= b < ny and cells[a, b] for a in (i - 1, i) for b in (j - 1, j))

    E.add(grid_slab("", cells, xs, ys, 0.0, 0.25), "structure", True, True, "building")
    for lev in range(1, n + 1):
        in_scene = lev <= spec.n_built
        role = ("roof" if lev == n else "structure") if in_scene else "unbuilt"
        top = "roof" if (lev == n and roof_built) else None
        E.add(grid_slab("", cells, xs, ys, lev * h, lev * h + t_deck), role, True, in_scene, "building", top)
        z = lev * h
        # Beams under the deck along every grid line bordering an occupied bay.
        for i in range(nx):
            for j in range(ny + 1):
                if (j < ny and cells[i, j]) or (j > 0 and cells[i, j - 1]):
                    E.boxes(
                        IFC_BEAM,
                        [
                            (
                                np.array([xs[i] + col / 2, ys[j] - beam_w / 2, z - beam_d]),
                                np.array([xs[i + 1] - col / 2, ys[j] + beam_w / 2, z]),
                            )
                        ],
                        role,
                        True,
                        in_scene,
                        "steel",
                    )
        for j in range(ny):
            for i in range(nx + 1):
                if (i < nx and cells[i, j]) or (i > 0 and cells[i - 1, j]):
                    E.boxes(
                        IFC_BEAM,
                        [
                            (
                                np.array([xs[i] - beam_w / 2, ys[j] + col / 2, z - beam_d]),
                                np.array([xs[i] + beam_w / 2, ys[j + 1] - col / 2, z]),
                            )
                        ],
                        role,
                        True,
                        in_scene,
                        "steel",
                    )
    for s in range(n):
        role, in_scene = _storey_state(spec, s)
        z0 = s * h + (0.25 if s == 0 else t_deck)
        z1 = (s + 1) * h - beam_d
        for i in range(nx + 1):
            for j in range(ny + 1):
                if node_used(i, j):
                    up = in_scene or (s == spec.n_built and rng.random() < 0.4)
                    E.boxes(
                        IFC_COLUMN,
                        [
                            (
                                np.array([xs[i] - col / 2, ys[j] - col / 2, z0]),
                                np.array([xs[i] + col / 2, ys[j] + col / 2, z1]),
                            )
                        ],
                        "structure" if up else role,
                        True,
                        up,
                        "steel",
                    )
        # Cladding with a ribbon window on the lower storeys, X-bracing in some open bays.
        for i, j, di, dj, lo, hi, along, side in _perimeter_edges(cells, xs, ys):
            outward = np.array([di, dj], float)
            if s < n_clad:
                lo_c = np.minimum(lo, hi) + np.maximum(outward, 0) * 0.2 + np.minimum(outward, 0) * 0.32
                hi_c = np.maximum(lo, hi) + np.maximum(outward, 0) * 0.32 + np.minimum(outward, 0) * 0.2
                zb, zt = s * h + 1.0, s * h + 2.2
                boxes = [
                    (np.r_[lo_c, s * h + 0.25], np.r_[hi_c, zb]),
                    (np.r_[lo_c, zt], np.r_[hi_c, (s + 1) * h + t_deck]),
                ]
                E.boxes(IFC_PLATE, boxes, role, True, in_scene, "cladding", None, side)
                g_lo, g_hi = lo_c.copy(), hi_c.copy()
                mid = 0.5 * (g_lo + g_hi)
                g_lo[1 - along], g_hi[1 - along] = mid[1 - along] - 0.02, mid[1 - along] + 0.02
                E.boxes(
                    IFC_WINDOW,
                    [(np.r_[g_lo, zb], np.r_[g_hi, zt])],
                    role,
                    True,
                    in_scene,
                    "glass",
                    None,
                    side,
                )
            elif rng.random() < 0.3:
                a, b = np.r_[lo, z0], np.r_[hi, z1]
                c_, d_ = np.r_[lo, z1], np.r_[hi, z0]
                E.bar(IFC_MEMBER, a, b, 0.16, None, role, True, in_scene, "steel")
                E.bar(IFC_MEMBER, c_, d_, 0.16, None, role, True, in_scene, "steel")
    # A small roof plant room off the centre (breaks near-symmetry).
    occ = np.argwhere(cells)
    ci, cj = (int(v) for v in occ[int(rng.integers(len(occ)))])
    zr = n * h + t_deck
    E.boxes(
        IFC_WALL,
        [
            (
                np.array([xs[ci] + 0.8, ys[cj] + 0.8, zr]),
                np.array(
                    [
                        xs[ci] + 0.8 + min(3.5, xs[ci + 1] - xs[ci] - 1.6),
                        ys[cj] + 0.8 + min(2.5, ys[cj + 1] - ys[cj] - 1.6),
                        zr + 2.6,
                    ]
                ),
            )
        ],
        roof_role,
        True,
        roof_built,
        "cladding",
        "roof",
    )


def _below_ground(rng: np.random.Generator, spec: BuildingSpec, E: _Elements, xs, ys, cells) -> dict:
    """A basement larger than the footprint, or foundations (footings, ground beams, piles). BIM only."""
    nx, ny = cells.shape
    info: dict = {"kind": spec.below}
    if spec.below == "basement":
        levels = int(rng.integers(1, 3))
        hb = float(rng.uniform(3.0, 3.4))
        # Larger than the footprint by different margins per side (an underground car park).
        m = rng.uniform(1.5, 5.0, 4)
        m[int(rng.integers(4))] = rng.uniform(4.0, 5.0)
        x0, x1, y0, y1 = xs[0] - m[3], xs[-1] + m[1], ys[0] - m[0], ys[-1] + m[2]
        zb = -levels * hb
        E.boxes(
            IFC_SLAB,
            [(np.array([x0, y0, zb - 0.3]), np.array([x1, y1, zb]))],
            "basement",
            True,
            False,
            "building",
        )
        E.boxes(
            IFC_SLAB,
            [(np.array([x0, y0, -0.65]), np.array([x1, y1, -0.35]))],
            "basement",
            True,
            False,
            "building",
        )
        t = 0.3
        for lo, hi in (
            ((x0, y0), (x1, y0 + t)),
            ((x0, y1 - t), (x1, y1)),
            ((x0, y0), (x0 + t, y1)),
            ((x1 - t, y0), (x1, y1)),
        ):
            E.boxes(IFC_WALL, [(np.r_[lo, zb], np.r_[hi, -0.65])], "basement", True, False, "building")
        for lev in range(1, levels):
            E.boxes(
                IFC_SLAB,
                [(np.array([x0, y0, -lev * hb - 0.3]), np.array([x1, y1, -lev * hb]))],
                "basement",
                True,
                False,
                "building",
            )
        gx = np.linspace(x0 + 2.5, x1 - 2.5, max(2, int((x1 - x0) / 7.5) + 1))
        gy = np.linspace(y0 + 2.5, y1 - 2.5, max(2, int((y1 - y0) / 7.5) + 1))
        for x in gx:
            for y in gy:
                E.boxes(
                    IFC_COLUMN,
                    [(np.array([x - 0.25, y - 0.25, zb]), np.array([x + 0.25, y + 0.25, -0.65]))],
                    "basement",
                    True,
                    False,
                    "building",
                )
        info.update(
            {
                "levels": levels,
                "depth_m": levels * hb + 0.3,
                "margins_m": [float(v) for v in m],
                "extent_m": [float(x0), float(y0), float(x1), float(y1)],
            }
        )
    elif spec.below == "foundations":
        pad = float(rng.uniform(1.8, 2.6))
        pile_len = float(rng.uniform(8.0, 14.0))
        zt, zb = -0.8, -1.6
        for i in range(nx + 1):
            for j in range(ny + 1):
                if not any(
                    0 <= a < nx and 0 <= b < ny and cells[a, b] for a in (i - 1, i) for b in (j - 1, j)
                ):
                    continue
                x, y = xs[i], ys[j]
                E.boxes(
                    IFC_FOOTING,
                    [(np.array([x - pad / 2, y - pad / 2, zb]), np.array([x + pad / 2, y + pad / 2, zt]))],
                    "foundation",
                    True,
                    False,
                    "building",
                )
                for dx in (-0.5, 0.5):
                    E.boxes(
                        IFC_PILE,
                        [
                            (
                                np.array([x + dx * pad / 2 - 0.3, y - 0.3, zb - pile_len]),
                                np.array([x + dx * pad / 2 + 0.3, y + 0.3, zb]),
                            )
                        ],
                        "foundation",
                        True,
                        False,
                        "building",
                    )
        for i, j, di, dj, lo, hi, along, side in _perimeter_edges(cells, xs, ys):
            a, b = np.minimum(lo, hi), np.maximum(lo, hi)
            w = np.where(np.arange(2) == along, 0.0, 0.3)
            E.boxes(
                IFC_BEAM, [(np.r_[a - w, -1.5], np.r_[b + w, -0.8])], "foundation", True, False, "building"
            )
        info.update({"pad_m": pad, "pile_length_m": pile_len, "depth_m": 1.6 + pile_len})
    return info


def generate_zoo_building(rng: np.random.Generator, spec: BuildingSpec) -> ZooBuilding:
    """A seeded building of the given kind (design frame, metres, Z-up)."""
    xs, ys, cells = _grid(rng, spec.shape, spec.near_symmetric)
    h = float(rng.uniform(3.0, 3.6)) if spec.structure != "steel" else float(rng.uniform(3.6, 4.2))
    E = _Elements()
    if spec.structure == "steel":
        _steel(rng, spec, E, xs, ys, cells, h)
    else:
        _concrete_or_masonry(rng, spec, E, xs, ys, cells, h)
    below = _below_ground(rng, spec, E, xs, ys, cells) if spec.below != "none" else {"kind": "none"}
    if spec.facade_sides:
        for e in E.items:  # the BIM is the chosen facades only; the building stands whole
            e.in_bim = e.side in spec.facade_sides
    info = {
        "structure": spec.structure,
        "shape": spec.shape,
        "near_symmetric": spec.near_symmetric,
        "n_bays": list(cells.shape),
        "extent_m": [float(xs[-1]), float(ys[-1])],
        "storey_height_m": h,
        "n_levels_bim": spec.n_levels,
        "n_levels_built": spec.n_built,
        "below_ground": below,
        "facade_sides": list(spec.facade_sides),
        "footprint_cells": cells.astype(int).tolist(),
    }
    return ZooBuilding(E.items, cells, xs, ys, spec, h, info)
