"""The construction site: the as-built building, textured ground, clutter not in the BIM, and the
frames that tie the design frame to the BIM file and to the metric Z-up world.

Frames (all 4x4):
* design D: metric, Z-up, ground at z = 0, building in the positive quadrant (where it is built);
* BIM B: the file's frame, x_b = A_up x_d / unit + origin (mm or cm, Y-up or Z-up, far origin);
* world W: metric Z-up, x_w = R_yaw x_d + t (a rigid placement).
So ``bim_to_world = W_from_D @ inv(B_from_D)`` is a similarity with scale = metres per BIM unit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bim_align.synthetic.bim_file import UNIT_M, bim_from_design
from bim_align.synthetic.building import Building, box_mesh, generate_building

LABEL_NAMES: dict[int, str] = {
    0: "sky",
    1: "building",
    2: "ground",
    3: "tree",
    4: "car",
    5: "container",
    6: "crane",
    7: "fence",
    8: "material",
}
LABEL_IDS: dict[str, int] = {v: k for k, v in LABEL_NAMES.items()}

ALPHA_CM = {u: 100.0 * m for u, m in UNIT_M.items()}


@dataclass
class Site:
    building: Building
    asbuilt_vertices: np.ndarray
    """[V,3] design-frame building vertices after the as-built deviations (same order as mesh())."""
    element_deviation: np.ndarray
    """[E,4,4] rigid as-built deviation of each element (design frame)."""
    vertices: np.ndarray
    """[V,3] whole scene (as-built building first), design frame."""
    faces: np.ndarray
    face_label: np.ndarray
    """[F] class id per scene triangle."""
    face_tint: np.ndarray
    """[F,3] per-object colour factor."""
    n_building_faces: int
    units: str
    up_axis: str
    B_from_D: np.ndarray
    W_from_D: np.ndarray
    ground_half_m: float
    face_material: np.ndarray | None = None
    """[F] texture atlas id per scene triangle (None: the class label picks the atlas)."""
    material_names: dict[int, str] | None = None
    """Atlas names by ``face_material`` id (None: ``LABEL_NAMES``)."""

    @property
    def bim_to_world(self) -> np.ndarray:
        return self.W_from_D @ np.linalg.inv(self.B_from_D)

    @property
    def alpha(self) -> float:
        return ALPHA_CM[self.units]

    def to_world(self, X: np.ndarray) -> np.ndarray:
        return X @ self.W_from_D[:3, :3].T + self.W_from_D[:3, 3]

    def building_centre(self) -> np.ndarray:
        v = self.asbuilt_vertices
        return 0.5 * (v.min(axis=0) + v.max(axis=0))


def axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def element_deviations(
    rng: np.random.Generator, b: Building, sigma_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Small rigid offsets per element (a few mm to cm), as a built frame differs from its model."""
    verts = []
    T = np.zeros((len(b.elements), 4, 4))
    for k, e in enumerate(b.elements):
        c = e.vertices.mean(axis=0)
        radius = float(np.linalg.norm(e.vertices - c, axis=1).max())
        t = np.clip(rng.normal(0, sigma_m, 3), -2.5 * sigma_m, 2.5 * sigma_m)
        # Tilt so the farthest vertex moves about sigma/2: long slabs barely rotate.
        ang = float(np.clip(rng.normal(0, 0.5 * sigma_m / max(radius, 1e-3)), -0.01, 0.01))
        R = axis_rotation(rng.standard_normal(3), ang)
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = c - R @ c + t
        T[k] = M
        verts.append(e.vertices @ R.T + M[:3, 3])
    return np.concatenate(verts), T


def cylinder_mesh(c: np.ndarray, r: float, z0: float, z1: float, n: int, r_top: float | None = None):
    r_top = r if r_top is None else r_top
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring0 = np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a), np.full(n, z0)], 1)
    ring1 = np.stack([c[0] + r_top * np.cos(a), c[1] + r_top * np.sin(a), np.full(n, z1)], 1)
    v = np.concatenate([ring0, ring1, [[c[0], c[1], z0], [c[0], c[1], z1]]])
    f = []
    for i in range(n):
        j = (i + 1) % n
        f += [(i, j, n + j), (i, n + j, n + i), (2 * n, j, i), (2 * n + 1, n + i, n + j)]
    return v, np.array(f, dtype=np.int64)


class SceneBuilder:
    """Scene triangles with a class label, a tint and a texture material per face.

    ``label_ids``/``material_ids`` default to the base generator's classes, whose material is the
    class itself; the site zoo passes larger tables (scaffold, huts; masonry, roof, ...).
    """

    def __init__(
        self, label_ids: dict[str, int] | None = None, material_ids: dict[str, int] | None = None
    ) -> None:
        self.label_ids = LABEL_IDS if label_ids is None else label_ids
        self.material_ids = self.label_ids if material_ids is None else material_ids
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.label: list[np.ndarray] = []
        self.material: list[np.ndarray] = []
        self.tint: list[np.ndarray] = []
        self.n = 0

    def add(
        self, v: np.ndarray, f: np.ndarray, label: str, tint, material: str | np.ndarray | None = None
    ) -> None:
        """Add triangles; ``material`` is a name, per-face material ids, or None for the label's own."""
        self.v.append(np.asarray(v, float))
        self.f.append(np.asarray(f) + self.n)
        self.label.append(np.full(len(f), self.label_ids[label], dtype=np.uint8))
        if isinstance(material, np.ndarray):
            self.material.append(material.astype(np.uint8))
        else:
            self.material.append(np.full(len(f), self.material_ids[material or label], dtype=np.uint8))
        self.tint.append(np.tile(np.asarray(tint, float), (len(f), 1)))
        self.n += len(v)

    def box(
        self, lo, hi, label: str, tint, yaw: float = 0.0, pivot=None, material: str | None = None
    ) -> None:
        v, f = box_mesh(np.asarray(lo, float), np.asarray(hi, float))
        if yaw:
            p = np.asarray(pivot, float)
            R = axis_rotation(np.array([0.0, 0.0, 1.0]), yaw)
            v = (v - p) @ R.T + p
        self.add(v, f, label, tint, material)


def ground_surface(
    B: SceneBuilder, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, half: float, n: int
) -> None:
    """A gently undulating ground grid, flat under and around the building."""
    c = 0.5 * (lo + hi)
    g = np.linspace(-half, half, n + 1)
    X, Y = np.meshgrid(c[0] + g, c[1] + g, indexing="ij")
    dx = np.maximum(0, np.maximum(lo[0] - X, X - hi[0]))
    dy = np.maximum(0, np.maximum(lo[1] - Y, Y - hi[1]))
    d = np.hypot(dx, dy)
    ramp = np.clip((d - 6.0) / 20.0, 0, 1)
    k = rng.uniform(0.02, 0.06, (3, 2))
    ph = rng.uniform(0, 2 * np.pi, (3, 2))
    Z = sum(np.sin(k[i, 0] * X + ph[i, 0]) * np.cos(k[i, 1] * Y + ph[i, 1]) for i in range(3))
    Z = -0.02 + 0.8 * ramp * Z  # slightly below the ground slab's underside
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b_, c_, d_ = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    F = np.concatenate([np.stack([a, b_, c_], -1).reshape(-1, 3), np.stack([a, c_, d_], -1).reshape(-1, 3)])
    B.add(V, F, "ground", (1.0, 1.0, 1.0))


class Placer:
    """Non-overlapping ground discs around the footprint box, drawn from one rng (clutter layout)."""

    def __init__(self, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> None:
        self.rng, self.lo, self.hi = rng, lo, hi
        self.placed: list[tuple[float, float, float]] = []  # (x, y, radius)

    def spot(self, r: float, near: float, far: float) -> tuple[float, float] | None:
        """A free disc of radius r at near..far metres outward from the footprint box, or None."""
        rng, lo, hi = self.rng, self.lo, self.hi
        for _ in range(200):
            side = rng.uniform(0, 2 * np.pi)
            dist = rng.uniform(near, far)
            # Distance outward from the footprint box along a random direction.
            c = 0.5 * (lo + hi)
            ext = 0.5 * (hi - lo)
            d = np.array([np.cos(side), np.sin(side)])
            s_box = min(ext[0] / max(abs(d[0]), 1e-6), ext[1] / max(abs(d[1]), 1e-6))
            p = c[:2] + d * (s_box + dist)
            if self.free(p[0], p[1], r):
                self.placed.append((float(p[0]), float(p[1]), r))
                return float(p[0]), float(p[1])
        return None

    def free(self, x: float, y: float, r: float) -> bool:
        return all(np.hypot(x - px, y - py) > r + rr + 0.5 for px, py, rr in self.placed)

    def claim(self, x: float, y: float, r: float) -> None:
        """Reserve a disc placed by other means (an object against the building)."""
        self.placed.append((float(x), float(y), float(r)))


def _solid_crane(B: SceneBuilder, rng: np.random.Generator, pl: Placer, height: float) -> None:
    """Tower crane beside the building: mast, jib over the site, counter-jib and counterweight."""
    p = pl.spot(2.0, 3.0, 6.0)
    if p is not None:
        H = height + rng.uniform(6.0, 10.0)
        m = 0.8
        B.box((p[0] - m, p[1] - m, 0), (p[0] + m, p[1] + m, H), "crane", (1, 1, 1))
        yaw = float(rng.uniform(0, 2 * np.pi))
        L, Lc = rng.uniform(22, 30), rng.uniform(8, 11)
        B.box(
            (p[0] - Lc, p[1] - 0.6, H),
            (p[0] + L, p[1] + 0.6, H + 1.4),
            "crane",
            (1, 1, 1),
            yaw,
            (p[0], p[1], 0),
        )
        B.box(
            (p[0] - Lc, p[1] - 1.2, H - 1.8),
            (p[0] - Lc + 3, p[1] + 1.2, H),
            "crane",
            (0.6, 0.6, 0.6),
            yaw,
            (p[0], p[1], 0),
        )
        B.box((p[0] - 1.2, p[1] - 1.2, H + 1.4), (p[0] + 1.2, p[1] + 1.2, H + 4.5), "crane", (1, 1, 1))


def containers(B: SceneBuilder, rng: np.random.Generator, pl: Placer, n: int) -> None:
    """Shipping containers standing free on the site."""
    for _ in range(n):
        p = pl.spot(3.5, 4.0, 16.0)
        if p is None:
            continue
        yaw = float(rng.uniform(0, np.pi))
        tint = rng.uniform(0.5, 1.5, 3)
        B.box(
            (p[0] - 3.0, p[1] - 1.2, 0),
            (p[0] + 3.0, p[1] + 1.2, 2.6),
            "container",
            tint,
            yaw,
            (p[0], p[1], 0),
        )


def vehicles(B: SceneBuilder, rng: np.random.Generator, pl: Placer, n: int) -> None:
    """Vehicles: body and cabin."""
    for _ in range(n):
        p = pl.spot(3.0, 4.0, 20.0)
        if p is None:
            continue
        yaw = float(rng.uniform(0, np.pi))
        tint = rng.uniform(0.4, 1.6, 3)
        B.box((p[0] - 2.3, p[1] - 0.9, 0.3), (p[0] + 2.3, p[1] + 0.9, 1.3), "car", tint, yaw, (p[0], p[1], 0))
        B.box(
            (p[0] - 1.0, p[1] - 0.85, 1.3),
            (p[0] + 1.0, p[1] + 0.85, 2.0),
            "car",
            tint * 0.8,
            yaw,
            (p[0], p[1], 0),
        )


def material_stacks(B: SceneBuilder, rng: np.random.Generator, pl: Placer, n: int) -> None:
    """Stacks of material (rebar, formwork)."""
    for _ in range(n):
        p = pl.spot(2.0, 3.0, 14.0)
        if p is None:
            continue
        yaw = float(rng.uniform(0, np.pi))
        for k in range(int(rng.integers(1, 4))):
            w = rng.uniform(0.8, 1.8)
            B.box(
                (p[0] - w, p[1] - 0.6, 0.3 * k),
                (p[0] + w, p[1] + 0.6, 0.3 * (k + 1)),
                "material",
                rng.uniform(0.7, 1.3, 3),
                yaw + rng.normal(0, 0.1),
                (p[0], p[1], 0),
            )


def trees(B: SceneBuilder, rng: np.random.Generator, pl: Placer, n: int) -> None:
    """Trees: trunk and a conical crown."""
    for _ in range(n):
        p = pl.spot(2.5, 10.0, 35.0)
        if p is None:
            continue
        th = rng.uniform(5, 10)
        v, f = cylinder_mesh(np.array(p), 0.25, 0.0, 0.45 * th, 7)
        B.add(v, f, "tree", (0.45, 0.35, 0.3))
        v, f = cylinder_mesh(np.array(p), rng.uniform(1.5, 2.8), 0.3 * th, th, 9, r_top=0.05)
        B.add(v, f, "tree", rng.uniform(0.8, 1.2, 3))


def fence(B: SceneBuilder, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> None:
    """Perimeter fence of panels with gaps, at a margin around the footprint."""
    margin = rng.uniform(18.0, 24.0)
    flo, fhi = lo[:2] - margin, hi[:2] + margin
    for axis in (0, 1):
        for side in (flo, fhi):
            a0, a1 = flo[1 - axis], fhi[1 - axis]
            s = a0
            while s < a1:
                w = rng.uniform(2.0, 3.5)
                if rng.random() < 0.85:
                    e = min(s + w, a1)
                    if axis == 0:
                        B.box((side[0] - 0.04, s, 0), (side[0] + 0.04, e, 2.0), "fence", (1, 1, 1))
                    else:
                        B.box((s, side[1] - 0.04, 0), (e, side[1] + 0.04, 2.0), "fence", (1, 1, 1))
                s += w + 0.1


def _clutter(
    B: SceneBuilder, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray, height: float
) -> None:
    """Trees, vehicles, containers, material stacks, a tower crane and a perimeter fence."""
    pl = Placer(rng, lo, hi)
    _solid_crane(B, rng, pl, height)
    containers(B, rng, pl, int(rng.integers(2, 5)))
    vehicles(B, rng, pl, int(rng.integers(3, 7)))
    material_stacks(B, rng, pl, int(rng.integers(2, 5)))
    trees(B, rng, pl, int(rng.integers(8, 16)))
    fence(B, rng, lo, hi)


def make_site(seed: int, deviation_sigma_m: float = 0.008) -> Site:
    """The whole seeded site in the design frame, with its BIM and world placements."""
    ss = np.random.SeedSequence(seed)
    r_bim, r_dev, r_site, r_frames = (np.random.default_rng(s) for s in ss.spawn(4))
    b = generate_building(r_bim)
    asb, T = element_deviations(r_dev, b, deviation_sigma_m)
    bv, bf, _ = b.mesh()

    B = SceneBuilder()
    B.add(asb, bf, "building", (1.0, 1.0, 1.0))
    lo, hi = bv.min(axis=0), bv.max(axis=0)
    half = 140.0
    ground_surface(B, r_site, lo, hi, half, 48)
    _clutter(B, r_site, lo, hi, b.height)

    # Units and up axis cycle with the seed so consecutive seeds cover every combination.
    units = ("mm", "cm")[seed % 2]
    up = ("Z", "Y")[(seed // 2) % 2]
    origin_m = r_frames.uniform(150.0, 600.0, 3) * r_frames.choice([-1.0, 1.0], 3)
    B_from_D = bim_from_design(up, units, origin_m)
    yaw = float(r_frames.uniform(0, 2 * np.pi))
    W_from_D = np.eye(4)
    W_from_D[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), yaw)
    W_from_D[:3, 3] = np.r_[r_frames.uniform(-80, 80, 2), r_frames.uniform(0, 20)]
    return Site(
        b,
        asb,
        T,
        np.concatenate(B.v),
        np.concatenate(B.f),
        np.concatenate(B.label),
        np.concatenate(B.tint),
        len(bf),
        units,
        up,
        B_from_D,
        W_from_D,
        half,
    )
