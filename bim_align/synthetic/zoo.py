"""The site zoo: construction sites of the kinds that fool a geometric initial alignment.

``zoo_site(seed)`` is the site's description (a ``SiteSpec``, deterministic in the seed; its kind is
``KINDS[seed % 12]``, everything else varies within the kind), ``make_zoo_site`` builds its scene,
and ``generate_zoo_survey`` writes a survey folder in the same layout as ``generate_survey`` (photos,
labels, depth, cameras.json, site.json with the ground truth, correspondences.json), so the
pipeline, flows and benchmarks run it unchanged. Differences from the base generator, on purpose:

* the BIM file lies in ``bim/`` (OBJ, PLY or GLB; mm, cm or m; Y- or Z-up; far origin) with its
  per-face element sidecar and no ``site.json`` beside it: like a user's mesh file it declares
  neither units nor up axis (a GLB is Y-up by the glTF spec). ``site.json`` records the truth and
  where the file is (``bim_file``).
* the BIM and the as-built differ: floors not built yet and a basement or foundations are in the
  BIM only, a facade-only BIM holds part of the building; scaffold, cranes, containers and huts
  stand on site but not in the BIM.

Seeds 1000-1011 are the frozen validation split (one site of every kind); seeds below 1000 are for
tuning. ``--split validation`` in ``benchmarks/accuracy.py`` reports them; nothing is tuned on them.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bim_align.errors import InputError
from bim_align.synthetic.bim_file import bim_from_design, bim_writer
from bim_align.synthetic.config import SynthConfig
from bim_align.synthetic.generate import (
    BimPlan,
    SurveyPlan,
    _prepare_out_dir,
    orbit_poses,
    resolve_synth_config,
    write_survey,
)
from bim_align.synthetic.site import (
    LABEL_NAMES,
    Placer,
    SceneBuilder,
    Site,
    axis_rotation,
    containers,
    element_deviations,
    fence,
    ground_surface,
    material_stacks,
    trees,
    vehicles,
)
from bim_align.synthetic.trajectory import arc_poses
from bim_align.synthetic.zoo_building import SIDE_NORMALS, BuildingSpec, ZooBuilding, generate_zoo_building
from bim_align.synthetic.zoo_clutter import containers_against, lattice_crane, scaffold, site_huts
from bim_align.synthetic.zoo_displace import (
    Displacement,
    apply_displacements,
    displaced_json,
    draw_displacements,
)

ZOO_VERSION = 1
VALIDATION_SEEDS = tuple(range(1000, 1012))
"""The frozen validation split: one site of every kind. Never tune on these."""

ZOO_LABEL_NAMES: dict[int, str] = {**LABEL_NAMES, 9: "scaffold", 10: "hut"}
ZOO_LABEL_IDS = {v: k for k, v in ZOO_LABEL_NAMES.items()}
ZOO_MATERIALS: dict[int, str] = {
    0: "sky",
    1: "building",
    2: "ground",
    3: "tree",
    4: "car",
    5: "container",
    6: "crane",
    7: "fence",
    8: "material",
    9: "masonry",
    10: "steel",
    11: "cladding",
    12: "roof",
    13: "glass",
    14: "scaffold",
    15: "timber",
    16: "hut",
}
"""Texture atlases: "building" is cast concrete, "roof" a nearly textureless membrane."""
ZOO_MATERIAL_IDS = {v: k for k, v in ZOO_MATERIALS.items()}


@dataclass(frozen=True)
class ZooKind:
    name: str
    description: str
    structure: str
    shape: str
    near_symmetric: bool = False
    below: str = "none"
    unbuilt_levels: int = 0
    """Storeys in the BIM not built yet (1..this, by seed)."""
    facade_only: int = 0
    """Facades in a facade-only BIM (0: the whole building)."""
    scaffold_sides: int = 0
    cranes: tuple[str, ...] = ()
    """"beside" (mast off a facade, jib across the roof) or "over" (mast in the courtyard or the jib
    low over the roof)."""
    containers_against: int = 0
    huts: int = 0
    fmt: str = "obj"
    up_axis: str = "Z"
    units: str = "mm"
    views: str = "orbit"
    """orbit (UAV orbit and passes) or facade (arcs in front of the BIM's facade)."""


KINDS: tuple[ZooKind, ...] = (
    ZooKind(
        "concrete-flat",
        "4-storey-ish concrete frame, full slabs, textureless flat roof, tower crane, "
        "scaffold on one facade, containers",
        "concrete",
        "rect",
        scaffold_sides=1,
        cranes=("beside",),
        containers_against=2,
        fmt="obj",
        up_axis="Z",
        units="mm",
    ),
    ZooKind(
        "u-basement",
        "U-shaped concrete frame, basement larger than the footprint, crane, scaffold",
        "concrete",
        "U",
        near_symmetric=True,
        below="basement",
        scaffold_sides=1,
        cranes=("beside",),
        fmt="obj",
        up_axis="Y",
        units="cm",
    ),
    ZooKind(
        "facade-only",
        "masonry building, the BIM is one facade only, photos in front of it",
        "masonry",
        "rect",
        facade_only=1,
        containers_against=1,
        fmt="ply",
        up_axis="Z",
        units="cm",
        views="facade",
    ),
    ZooKind(
        "t-shaped",
        "near-symmetric T-shaped concrete frame, crane, containers",
        "concrete",
        "T",
        near_symmetric=True,
        cranes=("beside",),
        containers_against=2,
        fmt="obj",
        up_axis="Y",
        units="mm",
    ),
    ZooKind(
        "steel-square",
        "near-square steel frame, crane jib low over the roof",
        "steel",
        "square",
        near_symmetric=True,
        cranes=("over",),
        fmt="glb",
        up_axis="Y",
        units="m",
    ),
    ZooKind(
        "masonry-huts",
        "L-shaped masonry building with site huts and containers against it",
        "masonry",
        "L",
        containers_against=2,
        huts=3,
        fmt="ply",
        up_axis="Y",
        units="mm",
    ),
    ZooKind(
        "unbuilt-floors",
        "concrete frame whose BIM has upper floors not built yet, crane",
        "concrete",
        "rect",
        unbuilt_levels=2,
        cranes=("beside",),
        scaffold_sides=1,
        fmt="obj",
        up_axis="Z",
        units="m",
    ),
    ZooKind(
        "steel-scaffold",
        "steel frame with scaffold wrapping two facades",
        "steel",
        "rect",
        scaffold_sides=2,
        containers_against=1,
        fmt="obj",
        up_axis="Z",
        units="cm",
    ),
    ZooKind(
        "foundations",
        "L-shaped concrete frame whose BIM has pad footings and piles",
        "concrete",
        "L",
        below="foundations",
        cranes=("beside",),
        fmt="glb",
        up_axis="Y",
        units="mm",
    ),
    ZooKind(
        "square-flat",
        "near-square concrete frame, textureless flat roof, site huts",
        "concrete",
        "square",
        near_symmetric=True,
        huts=2,
        fmt="ply",
        up_axis="Y",
        units="m",
    ),
    ZooKind(
        "u-courtyard-crane",
        "near-symmetric U-shaped masonry building, crane in the courtyard",
        "masonry",
        "U",
        near_symmetric=True,
        cranes=("over",),
        containers_against=1,
        fmt="glb",
        up_axis="Y",
        units="cm",
    ),
    ZooKind(
        "t-steel-unbuilt",
        "T-shaped steel frame, floors not built yet and a basement, scaffold",
        "steel",
        "T",
        below="basement",
        unbuilt_levels=1,
        scaffold_sides=1,
        containers_against=2,
        fmt="ply",
        up_axis="Z",
        units="mm",
    ),
)
KIND_NAMES = tuple(k.name for k in KINDS)


@dataclass
class SiteSpec:
    """Everything that defines a zoo site; geometry details follow from it and its seed."""

    seed: int
    kind: str
    split: str
    building: BuildingSpec
    scaffold_sides: tuple[int, ...]
    cranes: tuple[tuple[str, int], ...]
    """(mode, side) per crane."""
    containers_against: tuple[int, int]
    """(count, side)."""
    huts: tuple[int, int]
    """(count, side)."""
    free_containers: int
    fmt: str
    up_axis: str
    units: str
    origin_m: tuple[float, float, float]
    """BIM origin offset from the building (metres, design axes): far from the file's origin."""
    yaw_deg: float
    world_offset_m: tuple[float, float, float]
    views: str

    def to_json(self) -> dict:
        return asdict(self)


def split_of(seed: int) -> str:
    """'validation' (1000-1011, frozen), 'tuning' (< 1000) or 'extra' (above the split)."""
    return "validation" if seed in VALIDATION_SEEDS else "tuning" if seed < 1000 else "extra"


def kind_of(seed: int) -> ZooKind:
    return KINDS[seed % len(KINDS)]


def zoo_site(seed: int) -> SiteSpec:
    """The zoo site of ``seed`` (deterministic): kind ``KINDS[seed % 12]``, random within it."""
    if seed < 0:
        raise InputError(f"zoo seed {seed} is negative; use 0-999 for tuning, 1000-1011 for validation")
    k = kind_of(seed)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5A00]))
    n_built = int(rng.integers(3, 6))
    n_levels = n_built + (int(rng.integers(1, k.unbuilt_levels + 1)) if k.unbuilt_levels else 0)
    sides = list(rng.permutation(4))
    facade: tuple[int, ...] = ()
    if k.facade_only:
        s = int(sides[0])
        facade = (s,) if k.facade_only == 1 else (s, (s + 1) % 4)
    b = BuildingSpec(k.structure, k.shape, k.near_symmetric, n_levels, n_built, k.below, facade)
    # Sides: scaffold first (adjacent sides when it wraps a corner), then cranes, containers, huts.
    free = [int(s) for s in sides]
    scaf: list[int] = []
    if k.scaffold_sides:
        scaf = [free[0]] if k.scaffold_sides == 1 else [free[0], (free[0] + 1) % 4]
        free = [s for s in free if s not in scaf]

    def take() -> int:
        # Reuse sides once all four are spoken for (objects along a side keep apart via the Placer).
        return free.pop(0) if free else int(rng.integers(4))

    cranes = tuple((mode, take()) for mode in k.cranes)
    cont = (k.containers_against, take()) if k.containers_against else (0, -1)
    huts = (k.huts + int(rng.integers(0, 2)), take()) if k.huts else (0, -1)
    if cont[0]:
        cont = (cont[0] + int(rng.integers(0, 2)), cont[1])
    origin = rng.uniform(150.0, 900.0, 3) * rng.choice([-1.0, 1.0], 3)
    return SiteSpec(
        seed=seed,
        kind=k.name,
        split=split_of(seed),
        building=b,
        scaffold_sides=tuple(scaf),
        cranes=cranes,
        containers_against=cont,
        huts=huts,
        free_containers=int(rng.integers(1, 4)),
        fmt=k.fmt,
        up_axis=k.up_axis,
        units=k.units,
        origin_m=tuple(float(v) for v in origin),
        yaw_deg=float(rng.uniform(0, 360)),
        world_offset_m=(float(rng.uniform(-80, 80)), float(rng.uniform(-80, 80)), float(rng.uniform(0, 20))),
        views=k.views,
    )


@dataclass
class ZooSite:
    spec: SiteSpec
    site: Site
    """The rendered scene and its frames (``site.building`` is what stands on site)."""
    building: ZooBuilding
    """Every element, in the BIM or on site or both."""
    deviation: np.ndarray
    """[E,4,4] as-built deviation of every element of ``building``."""
    clutter: dict
    displaced: list[Displacement] = field(default_factory=list)
    """Elements moved off the BIM on purpose (empty unless ``displace`` was asked)."""

    @property
    def bim_index(self) -> list[int]:
        return [k for k, e in enumerate(self.building.elements) if e.in_bim]


def _face_materials(e, v: np.ndarray) -> np.ndarray:
    m = np.full(len(e.element.faces), ZOO_MATERIAL_IDS[e.material], np.uint8)
    if e.top_material is not None:
        t = v[e.element.faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        up = n[:, 2] > 0.9 * np.linalg.norm(n, axis=1)
        m[up] = ZOO_MATERIAL_IDS[e.top_material]
    return m


def _courtyard_centre(zb: ZooBuilding) -> np.ndarray | None:
    """Centre of the empty bays inside the footprint box that touch the building on 2+ sides."""
    empty = np.argwhere(~zb.cells)
    if len(empty) == 0:
        return None
    cx = 0.5 * (zb.xs[empty[:, 0]] + zb.xs[empty[:, 0] + 1])
    cy = 0.5 * (zb.ys[empty[:, 1]] + zb.ys[empty[:, 1] + 1])
    return np.array([cx.mean(), cy.mean()])


def make_zoo_site(spec: SiteSpec, deviation_sigma_m: float = 0.008, displace: int = 0) -> ZooSite:
    """Build the scene of a zoo site in the design frame, with its BIM and world placements.

    ``displace``: this many built elements stand 1-5 cm off the BIM (``zoo_displace``); 0 leaves
    the site exactly as without the option.
    """
    ss = np.random.SeedSequence([spec.seed, 104729])
    r_bld, r_dev, r_site, r_clut = (np.random.default_rng(s) for s in ss.spawn(4))
    zb = generate_zoo_building(r_bld, spec.building)
    _, T = element_deviations(r_dev, zb.as_building(), deviation_sigma_m)
    moves = []
    if displace > 0:
        # Its own stream (not spawned from ``ss``), so every other draw of the site is unchanged.
        moves = draw_displacements(np.random.default_rng([spec.seed, 104729, 0xD15]), zb, displace)
        T = apply_displacements(T, zb, moves)
    scene_idx = [k for k, e in enumerate(zb.elements) if e.in_scene]

    B = SceneBuilder(ZOO_LABEL_IDS, ZOO_MATERIAL_IDS)
    asb = []
    for k in scene_idx:
        e = zb.elements[k]
        v = e.element.vertices @ T[k][:3, :3].T + T[k][:3, 3]
        B.add(v, e.element.faces, "building", (1.0, 1.0, 1.0), _face_materials(e, e.element.vertices))
        asb.append(v)
    asb_v = np.concatenate(asb)
    n_building_faces = sum(len(f) for f in B.f)
    lo, hi = asb_v.min(axis=0), asb_v.max(axis=0)
    half = 140.0
    ground_surface(B, r_site, lo, hi, half, 48)

    pl = Placer(r_clut, lo, hi)
    runs = zb.runs()
    top = zb.built_height
    planned_top = max(top, max(float(e.element.vertices[:, 2].max()) for e in zb.elements if e.in_bim))
    clutter: dict = {"scaffold": [], "cranes": [], "containers_against": None, "huts": None}
    for side in spec.scaffold_sides:
        clutter["scaffold"].append(scaffold(B, r_clut, runs[side], top, pl))
    centre = 0.5 * (lo[:2] + hi[:2])
    for mode, side in spec.cranes:
        run = runs[side]
        court = _courtyard_centre(zb) if mode == "over" else None
        if court is not None and spec.building.shape == "U":
            base = court
        else:
            a = run.a0 + r_clut.uniform(0.25, 0.75) * run.length
            base = run.point(a, float(r_clut.uniform(4.5, 6.0)))
        to_c = centre - base
        yaw = float(np.arctan2(to_c[1], to_c[0]) + np.radians(r_clut.normal(0, 20)))
        far = float(np.linalg.norm(to_c)) + 0.5 * float(np.linalg.norm(hi[:2] - lo[:2]))
        jib = float(np.clip(far * r_clut.uniform(0.8, 1.05), 22.0, 45.0))
        # Cranes are set up to clear the building's planned height, not today's.
        H = planned_top + (
            float(r_clut.uniform(4.5, 6.5)) if mode == "over" else float(r_clut.uniform(7.0, 12.0))
        )
        clutter["cranes"].append(
            {
                "mode": mode,
                "side": side,
                **lattice_crane(B, r_clut, base, H, yaw, jib, float(r_clut.uniform(8, 11)), pl, planned_top),
            }
        )
    n, side = spec.containers_against
    if n:
        clutter["containers_against"] = containers_against(B, r_clut, runs[side], n, pl)
    n, side = spec.huts
    if n:
        clutter["huts"] = site_huts(B, r_clut, runs[side], n, pl)
    containers(B, r_clut, pl, spec.free_containers)
    vehicles(B, r_clut, pl, int(r_clut.integers(2, 6)))
    material_stacks(B, r_clut, pl, int(r_clut.integers(2, 5)))
    trees(B, r_clut, pl, int(r_clut.integers(6, 13)))
    fence(B, r_clut, lo, hi)

    # The BIM's origin sits far from the building; the world is the site's metric Z-up frame.
    B_from_D = bim_from_design(spec.up_axis, spec.units, np.asarray(spec.origin_m))
    W_from_D = np.eye(4)
    W_from_D[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), np.radians(spec.yaw_deg))
    W_from_D[:3, 3] = spec.world_offset_m
    site = Site(
        zb.as_building(scene_idx),
        asb_v,
        T[scene_idx],
        np.concatenate(B.v),
        np.concatenate(B.f),
        np.concatenate(B.label),
        np.concatenate(B.tint),
        n_building_faces,
        spec.units,
        spec.up_axis,
        B_from_D,
        W_from_D,
        half,
        np.concatenate(B.material),
        ZOO_MATERIALS,
    )
    return ZooSite(spec, site, zb, T, clutter, moves)


def _facade_poses(zs: ZooSite):
    """Arcs in front of the BIM's facade(s), framed on them (a facade survey)."""
    sides = zs.spec.building.facade_sides
    idx = [k for k, e in enumerate(zs.building.elements) if e.in_scene and e.side in sides]
    v = np.concatenate([zs.building.elements[k].element.vertices for k in idx])
    lo, hi = v.min(axis=0), v.max(axis=0)
    n = SIDE_NORMALS[list(sides)].sum(axis=0)
    facing = float(np.arctan2(n[1], n[0]))
    span = 110.0 if len(sides) == 1 else 150.0

    def poses(rng, n_images, centre, radius, vfov, cfg):
        c = 0.5 * (lo + hi)
        r = 0.5 * float(np.linalg.norm(hi - lo))
        return arc_poses(rng, n_images, c, r, vfov, facing, span, (14.0, 30.0))

    return poses


BIM_FILE_STEM = "bim/model"


def generate_zoo_survey(
    out_dir: str | Path, seed: int, cfg: SynthConfig | None = None, preset: str = "quick", displace: int = 0
) -> dict:
    """Write the survey of zoo site ``seed`` into ``out_dir`` (cleared first); returns a summary.

    ``displace`` > 0 moves that many built elements 1-5 cm off the BIM and records them in
    ``site.json`` (``bim_displaced``); 0 (the default) writes the same bytes as before the option.
    """
    cfg = resolve_synth_config(cfg, preset)
    t_start = time.perf_counter()
    spec = zoo_site(seed)
    out = Path(out_dir)
    _prepare_out_dir(out)
    zs = make_zoo_site(spec, cfg.deviation_sigma_m, displace)
    site = zs.site
    bim_idx = zs.bim_index
    elements = [zs.building.elements[k] for k in bim_idx]
    # GLB: float32 vertices about a node translation near the building (in BIM units).
    anchor = site.B_from_D[:3, :3] @ site.asbuilt_vertices.mean(axis=0) + site.B_from_D[:3, 3]
    header = [f"BIM-Align site zoo {seed} ({spec.kind})"]
    write, quantise = bim_writer(spec.fmt, header, anchor)
    bim_file = f"{BIM_FILE_STEM}.{spec.fmt}"
    bim = BimPlan(
        [e.element for e in elements],
        zs.deviation[bim_idx],
        np.array([e.in_scene for e in elements]),
        bim_file,
        f"{BIM_FILE_STEM}_elements.json",
        write,
        quantise,
    )
    ss = np.random.SeedSequence([seed, 7919, 0x5A00])
    used = sorted(set(np.unique(site.face_material).tolist()) - {0})
    poses = _facade_poses(zs) if spec.views == "facade" else orbit_poses
    roles = {e.element.id: e.role for e in elements}
    info = {
        "building": zs.building.info,
        "zoo": {
            "version": ZOO_VERSION,
            "kind": spec.kind,
            "kind_index": KIND_NAMES.index(spec.kind),
            "description": kind_of(seed).description,
            "split": spec.split,
            "spec": spec.to_json(),
            "clutter": zs.clutter,
        },
        "bim_file": bim_file,
        "bim_format": spec.fmt,
        "bim_elements_file": bim.elements_file,
        "bim_declares": {"units": None, "up_axis": "y" if spec.fmt == "glb" else None},
        "bim_element_roles": roles,
        "bim_not_on_site": sorted(e.element.id for e in elements if not e.in_scene),
        "bim_origin_m": list(spec.origin_m),
    }
    if zs.displaced:
        info["bim_displaced"] = displaced_json(zs.building, zs.displaced)
    plan = SurveyPlan(
        seed,
        preset,
        bim,
        tuple(np.random.default_rng(s) for s in ss.spawn(4)),
        ZOO_LABEL_NAMES,
        [ZOO_MATERIALS[i] for i in used],
        poses,
        info,
        {"zoo_kind": spec.kind, "split": spec.split, "bim_file": bim_file, "footprint": spec.building.shape},
    )
    return write_survey(out, site, plan, cfg, t_start)
