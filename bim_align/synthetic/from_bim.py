"""A synthetic survey of a *given* BIM file: its elements stand on a generated site, some left out.

``generate_bim_survey(out, [model.ifc], removed_ids=...)`` reads the BIM through the project's own
reader (``bim_align.io.bim.read_bim_files``, the load-bim stage's, so both see the same elements in
the file's own units and up axis), puts every element not in ``removed_ids`` on a generated site (the
base generator's ground, clutter, textures, small rigid as-built deviations and orbit trajectory)
and writes the survey folder of ``write_survey``. The BIM file is copied unchanged into ``bim/``;
``site.json`` records the truth as the site zoo does (``bim_element_roles``: id -> IFC class,
``bim_not_on_site``: the removed ids), so ``progress/score.py`` scores a run of it, plus
``bim_config`` (the reader's filters: the pipeline must load the BIM with the same ones).
"""

from __future__ import annotations

import shutil
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from bim_align.errors import InputError
from bim_align.io.bim import read_bim_files
from bim_align.io.config import BimConfig
from bim_align.io.ifc import ElementMesh
from bim_align.synthetic.bim_file import UNIT_M, bim_from_design
from bim_align.synthetic.building import Building, Element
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

FROM_BIM_VERSION = 1
BIM_DIR = "bim"
ELEMENTS_FILE = f"{BIM_DIR}/model_elements.json"
"""The per-face element sidecar (``bim_elements.json`` format) of the written BIM."""
GROUND_HALF_M = 140.0
"""Half side of the generated ground (the base generator's)."""


def design_from_bim(mesh: ElementMesh) -> np.ndarray:
    """4x4 BIM -> design (metric, Z-up, the BIM's lowest point at z = 0, its box in the positive quadrant).

    Raises ``InputError`` for units or an up axis the synthetic frames do not cover."""
    units, up = mesh.units, (mesh.up_axis or "").upper()
    if units not in UNIT_M or up not in ("Z", "Y"):
        raise InputError(
            f"{', '.join(mesh.sources)}: a synthetic survey needs a BIM in {'/'.join(UNIT_M)} with a +Z or +Y "
            f"up axis (it has units {units!r}, up {mesh.up_axis!r}); declare them with bim.units / bim.up_axis"
        )
    B0 = bim_from_design(up, units, np.zeros(3))
    D0 = np.linalg.inv(B0)
    lo = (mesh.vertices @ D0[:3, :3].T).min(axis=0)
    # x_b = (A x_d + origin) / unit, and x_d = A^T (unit x_b) - lo  =>  origin = A lo.
    return np.linalg.inv(bim_from_design(up, units, B0[:3, :3] @ lo * UNIT_M[units]))


def bim_design_elements(mesh: ElementMesh, D_from_B: np.ndarray) -> list[Element]:
    """One generator ``Element`` per BIM element (design frame); its corners are its distinct vertices."""
    V = mesh.vertices @ D_from_B[:3, :3].T + D_from_B[:3, 3]
    elements = []
    for k, (eid, cls) in enumerate(zip(mesh.element_ids, mesh.element_classes)):
        f = mesh.faces[mesh.face_element == k]
        used, local = np.unique(f, return_inverse=True)
        v = V[used]
        elements.append(Element(eid, cls, v, local.reshape(-1, 3).astype(np.int64), np.unique(v, axis=0)))
    return elements


def top_exposed(elements: Sequence[Element], tol_m: float = 0.05) -> list[int]:
    """Elements no other element covers from above (their top face is open to the sky): the ones a
    UAV survey sees best, so leaving one out is visible. Judged on the boxes' footprints."""
    lo = np.array([e.vertices.min(axis=0) for e in elements])
    hi = np.array([e.vertices.max(axis=0) for e in elements])
    out = []
    for k in range(len(elements)):
        over = (
            (lo[:, 0] < hi[k, 0] - tol_m)
            & (hi[:, 0] > lo[k, 0] + tol_m)
            & (lo[:, 1] < hi[k, 1] - tol_m)
            & (hi[:, 1] > lo[k, 1] + tol_m)
            & (lo[:, 2] >= hi[k, 2] - tol_m)
        )
        over[k] = False
        if not over.any():
            out.append(k)
    return out


def choose_removed(elements: Sequence[Element], n: int, seed: int, min_height_m: float = 0.3) -> list[str]:
    """``n`` element ids to leave off the site, drawn (seeded) from the top-exposed elements at least
    ``min_height_m`` tall (a thin strip left out would be below the survey's resolution)."""
    cand = [k for k in top_exposed(elements) if float(np.ptp(elements[k].vertices[:, 2])) >= min_height_m]
    if len(cand) < n:
        raise InputError(f"only {len(cand)} top-exposed elements can be left out; ask for at most that many")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xB1F]))
    return sorted(elements[k].id for k in rng.choice(cand, size=n, replace=False))


def ifc_assemblies(paths: Sequence[str | Path]) -> dict[str, list[str]]:
    """Parent GlobalId -> the GlobalIds of the parts it is made of (``IfcRelAggregates``), over the IFC
    files among ``paths``: a wall modelled as courses of blocks (``IfcBuildingElementPart``) is not
    built yet when none of its parts is, so a survey leaves out whole assemblies."""
    from bim_align.io.ifc import _open_ifc

    groups: dict[str, list[str]] = {}
    for p in map(Path, paths):
        if p.suffix.lower() not in (".ifc", ".ifczip"):
            continue
        for rel in _open_ifc(p).by_type("IfcRelAggregates"):
            parts = [o.GlobalId for o in rel.RelatedObjects if o.is_a("IfcElement")]
            if parts and rel.RelatingObject.is_a("IfcElement"):
                groups.setdefault(rel.RelatingObject.GlobalId, []).extend(parts)
    return {k: sorted(v) for k, v in groups.items()}


def choose_removed_assemblies(
    groups: dict[str, list[str]], ids: Sequence[str], n: int, seed: int, min_parts: int = 3
) -> dict[str, list[str]]:
    """``n`` assemblies (seeded) of at least ``min_parts`` parts, every part an element of ``ids``."""
    have = set(ids)
    cand = sorted(g for g, parts in groups.items() if len(parts) >= min_parts and set(parts) <= have)
    if len(cand) < n:
        raise InputError(f"only {len(cand)} assemblies of {min_parts}+ parts can be left out; ask for fewer")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA55]))
    return {g: groups[g] for g in sorted(rng.choice(cand, size=n, replace=False).tolist())}


def ids_outside_box(mesh: ElementMesh, lo: Sequence[float], hi: Sequence[float]) -> list[str]:
    """Ids of the elements whose centre lies outside the box [lo, hi] (BIM units and axes): with them in
    ``BimConfig.exclude_ids`` a part of a large model makes a smaller site."""
    lo_, hi_ = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    out = []
    for k, eid in enumerate(mesh.element_ids):
        c = mesh.vertices[np.unique(mesh.faces[mesh.face_element == k])].mean(axis=0)
        if not (np.all(c >= lo_) and np.all(c <= hi_)):
            out.append(eid)
    return out


def _site_clutter(B: SceneBuilder, rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> None:
    """The base generator's loose clutter (no crane: its jib would hide a low building)."""
    pl = Placer(rng, lo, hi)
    containers(B, rng, pl, int(rng.integers(1, 4)))
    vehicles(B, rng, pl, int(rng.integers(2, 5)))
    material_stacks(B, rng, pl, int(rng.integers(2, 4)))
    trees(B, rng, pl, int(rng.integers(6, 12)))
    fence(B, rng, lo, hi)


def make_bim_site(
    mesh: ElementMesh,
    elements: list[Element],
    built: np.ndarray,
    D_from_B: np.ndarray,
    seed: int,
    deviation_sigma_m: float,
    clutter: bool = True,
) -> tuple[Site, np.ndarray]:
    """The scene of the built elements with ground and clutter; (site, deviation [E,4,4] of every element)."""
    ss = np.random.SeedSequence([seed, 0xB1A])
    r_dev, r_site, r_frames, r_tint = (np.random.default_rng(s) for s in ss.spawn(4))
    everything = Building(elements, np.zeros((0, 0), bool), np.zeros(0), np.zeros(0), "bim", 0, 0.0, (0, 0))
    _, T = element_deviations(r_dev, everything, deviation_sigma_m)
    idx = np.flatnonzero(built)
    B = SceneBuilder()
    asb = []
    for k in idx:
        e = elements[k]
        v = e.vertices @ T[k][:3, :3].T + T[k][:3, 3]
        # A mild tint per element, as neighbouring blocks and panels differ a little on site.
        B.add(v, e.faces, "building", r_tint.uniform(0.85, 1.15, 3))
        asb.append(v)
    asb_v = np.concatenate(asb)
    n_building_faces = sum(len(f) for f in B.f)
    lo, hi = asb_v.min(axis=0), asb_v.max(axis=0)
    ground_surface(B, r_site, lo, hi, GROUND_HALF_M, 48)
    if clutter:
        _site_clutter(B, r_site, lo, hi)
    W_from_D = np.eye(4)
    W_from_D[:3, :3] = axis_rotation(np.array([0.0, 0.0, 1.0]), float(r_frames.uniform(0, 2 * np.pi)))
    W_from_D[:3, 3] = np.r_[r_frames.uniform(-80, 80, 2), r_frames.uniform(0, 20)]
    site = Site(
        Building(
            [elements[k] for k in idx],
            np.zeros((0, 0), bool),
            np.zeros(0),
            np.zeros(0),
            "bim",
            0,
            0.0,
            (0, 0),
        ),
        asb_v,
        T[idx],
        np.concatenate(B.v),
        np.concatenate(B.f),
        np.concatenate(B.label),
        np.concatenate(B.tint),
        n_building_faces,
        mesh.units,
        (mesh.up_axis or "z").upper(),
        np.linalg.inv(D_from_B),
        W_from_D,
        GROUND_HALF_M,
    )
    return site, T


def _copy_sources(sources: Sequence[Path], first: Path) -> None:
    """Write the BIM files unchanged: the first at ``first``, the others beside it."""
    first.parent.mkdir(parents=True, exist_ok=True)
    for i, src in enumerate(sources):
        shutil.copyfile(src, first if i == 0 else first.parent / src.name)


def _site_info(
    sources: Sequence[Path],
    mesh: ElementMesh,
    elements: Sequence[Element],
    site: Site,
    bim_cfg: BimConfig,
    removed: list[str],
    assemblies: dict[str, list[str]],
) -> dict:
    """The site.json entries of a given-BIM survey: where the BIM is, how to read it, and the truth."""
    return {
        "building": {
            "source": [s.name for s in sources],
            "n_elements": len(elements),
            "n_removed": len(removed),
            "extent_m": (site.asbuilt_vertices.max(axis=0) - site.asbuilt_vertices.min(axis=0)).tolist(),
            "from_bim_version": FROM_BIM_VERSION,
        },
        "bim_file": f"{BIM_DIR}/{sources[0].name}",
        "bim_files": [f"{BIM_DIR}/{s.name}" for s in sources],
        "bim_format": sources[0].suffix.lower().lstrip("."),
        "bim_elements_file": ELEMENTS_FILE,
        "bim_declares": {"units": mesh.units, "up_axis": mesh.up_axis},
        "bim_config": bim_cfg.model_dump(mode="json"),
        "bim_element_roles": {e.id: e.ifc_class for e in elements},
        "bim_not_on_site": removed,
        "bim_removed_assemblies": assemblies,
    }


def generate_bim_survey(
    out_dir: str | Path,
    bim_paths: Sequence[str | Path],
    removed_ids: Sequence[str] | None = None,
    n_removed: int = 0,
    n_removed_assemblies: int = 0,
    seed: int = 0,
    cfg: SynthConfig | None = None,
    preset: str = "quick",
    bim_cfg: BimConfig | None = None,
    clutter: bool = True,
) -> dict:
    """Write the survey of a site built from ``bim_paths`` into ``out_dir`` (cleared first); returns a summary.

    ``removed_ids`` (else ``n_removed`` drawn by ``choose_removed``) are in the BIM but not on site, and
    so are the parts of ``n_removed_assemblies`` IFC assemblies (``choose_removed_assemblies``: whole walls).
    ``bim_cfg`` filters the elements as the pipeline's ``bim`` config does (e.g. ``exclude_ids`` from
    ``ids_outside_box`` for a part of the model); it is recorded in site.json as ``bim_config``.
    """
    cfg = resolve_synth_config(cfg, preset)
    bim_cfg = bim_cfg or BimConfig()
    t_start = time.perf_counter()
    sources = [Path(p) for p in bim_paths]
    mesh = read_bim_files(sources, bim_cfg)
    D_from_B = design_from_bim(mesh)
    elements = bim_design_elements(mesh, D_from_B)
    ids = [e.id for e in elements]
    removed = sorted(removed_ids) if removed_ids is not None else choose_removed(elements, n_removed, seed)
    assemblies = (
        choose_removed_assemblies(ifc_assemblies(sources), ids, n_removed_assemblies, seed)
        if n_removed_assemblies
        else {}
    )
    removed = sorted(set(removed).union(*assemblies.values()))
    unknown = sorted(set(removed) - set(ids))
    if unknown:
        raise InputError(f"removed ids {unknown[:5]} are not elements of {', '.join(map(str, sources))}")
    built = np.array([i not in set(removed) for i in ids])
    if not built.any():
        raise InputError("every element was removed from the site; leave at least one standing")
    out = Path(out_dir)
    _prepare_out_dir(out)
    site, T = make_bim_site(mesh, elements, built, D_from_B, seed, cfg.deviation_sigma_m, clutter)
    bim_file = f"{BIM_DIR}/{sources[0].name}"
    bim = BimPlan(
        elements,
        T,
        built,
        bim_file,
        ELEMENTS_FILE,
        lambda path, _v, _f: _copy_sources(sources, path),
        lambda x: np.asarray(x, np.float64),
    )
    info = _site_info(sources, mesh, elements, site, bim_cfg, removed, assemblies)
    plan = SurveyPlan(
        seed,
        preset,
        bim,
        tuple(np.random.default_rng(s) for s in np.random.SeedSequence([seed, 7919, 0xB1A]).spawn(4)),
        LABEL_NAMES,
        [LABEL_NAMES[i] for i in sorted(LABEL_NAMES) if i != 0],
        orbit_poses,
        info,
        {"bim_file": bim_file, "n_elements": len(elements), "removed": removed},
    )
    return write_survey(out, site, plan, cfg, t_start)
