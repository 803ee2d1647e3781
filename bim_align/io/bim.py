"""BIM ingestion: IFC/IFC-ZIP (ifcopenshell) and mesh files (trimesh) into one element-tagged mesh.

Outputs in the run folder (``run/bim/``):
  bim.ply        the merged triangle mesh in the BIM's own frame and units (float32 vertices: for
                 viewers and open3d; coordinates far from the origin lose precision there)
  mesh.npz       the authoritative copy: ``vertices`` float64 [V,3], ``faces`` int64 [F,3],
                 ``face_element`` int32 [F] (index into elements.json's ``ids``)
  elements.json  ``{"ids": [...], "classes": [...], "face_element": [...], "units", "alpha_cm_per_bim_unit"}``

Units: IFC files carry their length unit (the mesh stays in it; alpha = cm per unit). Mesh files
take ``cfg.units``, else a synthetic survey's ``site.json`` beside the file (``units`` and
``alpha_cm_per_bim_unit``), else stay ``unknown`` (alpha None: metrics in cm are then not possible).
Per-face element ids for mesh files come from a ``bim_elements.json`` / ``<stem>_elements.json``
sidecar when its face count matches, else one element per scene node.

Several files are merged into the first file's unit (one project's sub-models share a frame).

Readers: each file format is a ``BimReader`` in ``BIM_READERS`` (``ifc``, ``mesh``), which declares its
name (``bim.reader`` selects it; 'auto' goes by the suffixes it declares), the ``BimConfig`` fields and
sidecar files it reads and its own settings, if any (``bim.reader_options[name]``): those make its cache
token, the key under which a parsed file is reused. Adding one is one ``register_bim_reader`` call
(docs/EXTENDING.md).
"""

from __future__ import annotations

import dataclasses
import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ValidationError

from bim_align.artifacts import BimArtifact
from bim_align.errors import InputError
from bim_align.hashing import sha256_file
from bim_align.io.config import BimConfig
from bim_align.io.ifc import DEFAULT_MAX_ZIP_BYTES, DEFAULT_MAX_ZIP_RATIO, ElementMesh, read_ifc, unit_name
from bim_align.run_folder import RunFolder, atomic_dir

if TYPE_CHECKING:
    import trimesh

MESH_SUFFIXES = {".obj", ".ply", ".stl", ".glb", ".gltf", ".off"}
IFC_SUFFIXES = {".ifc", ".ifczip"}
_UNIT_M = {"m": 1.0, "dm": 0.1, "cm": 0.01, "mm": 0.001, "ft": 0.3048, "in": 0.0254}


def metres_per_unit(units: str | None) -> float | None:
    return None if units is None else _UNIT_M.get(units.strip().lower())


def _sidecar_elements(path: Path, n_faces: int) -> tuple[np.ndarray, list[str], list[str]] | None:
    for cand in (path.with_name(f"{path.stem}_elements.json"), path.with_name("bim_elements.json")):
        if not cand.is_file():
            continue
        data = json.loads(cand.read_text())
        fe = data.get("face_element")
        if fe is None or len(fe) != n_faces:
            continue
        elements = {str(k): str(v) for k, v in (data.get("elements") or {}).items()}
        keys = [str(x) for x in fe]
        ids = list(dict.fromkeys(keys))
        index = {k: i for i, k in enumerate(ids)}
        return (
            np.array([index[k] for k in keys], dtype=np.int32),
            ids,
            [elements.get(k, "element") for k in ids],
        )
    return None


def _site_info(path: Path) -> dict:
    site = path.with_name("site.json")
    return json.loads(site.read_text()) if site.is_file() else {}


def normalize_axis(axis: str | None) -> str | None:
    """'Z', '+z', 'z' -> 'z'; '-Y' -> '-y'; None stays None."""
    if axis is None:
        return None
    a = str(axis).strip().lower().lstrip("+")
    if a not in {"x", "y", "z", "-x", "-y", "-z"}:
        raise InputError(f"up axis '{axis}' is not one of x, y, z, -x, -y, -z")
    return a


def axis_vector(axis: str) -> np.ndarray:
    a = normalize_axis(axis)
    v = np.zeros(3)
    v["xyz".index(a[-1])] = -1.0 if a.startswith("-") else 1.0
    return v


def read_mesh_file(path: str | Path, units: str | None = None, up_axis: str | None = None) -> ElementMesh:
    """A mesh file (OBJ/PLY/STL/GLB/GLTF/OFF) as an ElementMesh, scenes flattened with their transforms."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise InputError(f"BIM file {path} does not exist; check the --bim path")
    try:
        # process=False keeps the file's face order so a per-face sidecar still lines up.
        scene = trimesh.load(str(path), force="scene", process=False, maintain_order=True)
    except Exception as e:
        raise InputError(
            f"{path}: trimesh could not read it ({type(e).__name__}: {e}); export OBJ, PLY, STL, GLB or IFC"
        ) from e
    verts, faces, face_el, ids, classes = [], [], [], [], []
    offset = 0
    for node in scene.graph.nodes_geometry:
        transform, geom_name = scene.graph[node]
        geom = scene.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        v = trimesh.transform_points(np.asarray(geom.vertices, dtype=np.float64), transform)
        verts.append(v)
        faces.append(np.asarray(geom.faces, dtype=np.int64) + offset)
        face_el.append(np.full(len(geom.faces), len(ids), dtype=np.int32))
        ids.append(str(node))
        classes.append(str(geom_name))
        offset += len(v)
    if not faces:
        raise InputError(
            f"{path}: the BIM has no triangle faces (point clouds and line drawings "
            "cannot be aligned); export the model's surfaces"
        )
    F = np.vstack(faces)
    fe = np.concatenate(face_el)
    side = _sidecar_elements(path, len(F))
    if side is not None:
        fe, ids, classes = side
    site = _site_info(path)
    site_units, site_alpha = site.get("units"), site.get("alpha_cm_per_bim_unit")
    u = units or site_units
    m = metres_per_unit(u)
    if m is None and site_alpha is not None and u == site_units:
        m = float(site_alpha) / 100.0
    up = up_axis or site.get("up_axis") or ("y" if path.suffix.lower() in {".glb", ".gltf"} else None)
    return ElementMesh(
        np.vstack(verts), F, fe, ids, classes, u or "unknown", m, [str(path)], up_axis=normalize_axis(up)
    )


def _filter(mesh: ElementMesh, cfg: BimConfig, path: str) -> ElementMesh:
    keep_el = np.ones(len(mesh.element_ids), dtype=bool)
    if cfg.include_classes:
        keep_el &= np.array([c in cfg.include_classes for c in mesh.element_classes], dtype=bool)
    if cfg.exclude_classes:
        keep_el &= ~np.array([c in cfg.exclude_classes for c in mesh.element_classes], dtype=bool)
    if cfg.exclude_ids:
        drop = set(cfg.exclude_ids)
        keep_el &= ~np.array([i in drop for i in mesh.element_ids], dtype=bool)
    if keep_el.all():
        return mesh
    if not keep_el.any():
        raise InputError(
            f"{path}: the class/id filters remove every element "
            f"({len(mesh.element_ids)} elements); relax include_classes/exclude_classes/exclude_ids"
        )
    return _subset(mesh, keep_el)


def _subset(mesh: ElementMesh, keep_el: np.ndarray) -> ElementMesh:
    keep_f = keep_el[mesh.face_element]
    new_index = np.cumsum(keep_el) - 1
    F = mesh.faces[keep_f]
    used, inv = np.unique(F, return_inverse=True)
    return ElementMesh(
        mesh.vertices[used],
        inv.reshape(-1, 3).astype(np.int64),
        new_index[mesh.face_element[keep_f]].astype(np.int32),
        [i for i, k in zip(mesh.element_ids, keep_el) if k],
        [c for c, k in zip(mesh.element_classes, keep_el) if k],
        mesh.units,
        mesh.metres_per_unit,
        mesh.sources,
        mesh.up_axis,
    )


@dataclass(frozen=True)
class ReadLimits:
    """Safety limits every reader honours (``InputConfig``)."""

    max_zip_bytes: int = DEFAULT_MAX_ZIP_BYTES
    max_zip_ratio: float = DEFAULT_MAX_ZIP_RATIO


@dataclass(frozen=True)
class BimReader:
    """One BIM file format: how it is chosen, read, and what its parsed result depends on."""

    name: str
    """The ``bim.reader`` value that selects it."""
    suffixes: tuple[str, ...]
    """Lower-case file suffixes (with the dot) it reads when ``bim.reader`` is 'auto'."""
    read: Callable[[Path, BimConfig, ReadLimits, BaseModel | None], ElementMesh]
    """Read one file and apply the config's filters (``check_geometry`` runs after it). The last argument is
    its own settings (an ``options`` instance) or None."""
    fields: tuple[str, ...] = ()
    """The ``BimConfig`` fields it reads."""
    sidecars: Callable[[Path], list[Path]] = lambda path: []
    """Files beside the BIM file that it reads too."""
    options: type[BaseModel] | None = None
    """Its own settings, validated from ``bim.reader_options[name]``."""

    def settings(self, cfg: BimConfig) -> BaseModel | None:
        raw = cfg.reader_options.get(self.name, {})
        if self.options is None:
            if raw:
                raise InputError(
                    f"bim.reader_options.{self.name}: the '{self.name}' reader has no settings; remove them"
                )
            return None
        try:
            return self.options.model_validate(raw)
        except ValidationError as e:
            raise InputError(f"bim.reader_options.{self.name} is not valid: {e}") from e

    def cache_token(self, path: Path, cfg: BimConfig) -> tuple[str, ...]:
        """What a parsed file depends on: the reader, the file's and its sidecars' content, the declared
        fields and its own settings (any other setting may change without a re-parse)."""
        opts = self.settings(cfg)
        sides = [c for c in self.sidecars(path) if c.is_file()]
        return (
            self.name,
            str(path.resolve()),
            sha256_file(path),
            *(f"{c.name}:{sha256_file(c)}" for c in sides),
            json.dumps({f: getattr(cfg, f) for f in self.fields}, sort_keys=True),
            opts.model_dump_json() if opts is not None else "",
        )


BIM_READERS: dict[str, BimReader] = {}
"""The readers by name, in registration order (the first whose suffix matches wins under 'auto')."""


def register_bim_reader(reader: BimReader) -> BimReader:
    """Add a reader (a name already taken is an error: a plugin must not silently replace a built-in)."""
    if reader.name in BIM_READERS or reader.name == "auto":
        raise ValueError(f"a BIM reader named '{reader.name}' already exists; choose another name")
    BIM_READERS[reader.name] = reader
    return reader


def bim_reader(path: Path, cfg: BimConfig) -> BimReader:
    """The reader ``cfg.reader`` names, or under 'auto' the first whose suffixes match ``path``."""
    if cfg.reader != "auto":
        if cfg.reader not in BIM_READERS:
            raise InputError(
                f"bim.reader '{cfg.reader}' is not a BIM reader; use 'auto' or one of {sorted(BIM_READERS)}"
            )
        return BIM_READERS[cfg.reader]
    suffix = path.suffix.lower()
    for r in BIM_READERS.values():
        if suffix in r.suffixes:
            return r
    known = ", ".join(s for r in BIM_READERS.values() for s in r.suffixes)
    raise InputError(f"{path}: unsupported BIM format '{suffix}'; use one of {known} (or set bim.reader)")


def _read_ifc_file(path: Path, cfg: BimConfig, limits: ReadLimits, _opts: BaseModel | None) -> ElementMesh:
    # an IFC's own length unit wins over cfg.units: it is part of the file
    return read_ifc(
        path,
        cfg.include_classes,
        cfg.exclude_classes,
        cfg.exclude_ids,
        max_zip_bytes=limits.max_zip_bytes,
        max_zip_ratio=limits.max_zip_ratio,
    )


def _read_mesh(path: Path, cfg: BimConfig, _limits: ReadLimits, _opts: BaseModel | None) -> ElementMesh:
    return _filter(read_mesh_file(path, cfg.units, cfg.up_axis), cfg, str(path))


def _mesh_sidecars(path: Path) -> list[Path]:
    return [
        path.with_name(f"{path.stem}_elements.json"),
        path.with_name("bim_elements.json"),
        path.with_name("site.json"),
    ]


register_bim_reader(
    BimReader(
        "ifc",
        tuple(sorted(IFC_SUFFIXES)),
        _read_ifc_file,
        fields=("include_classes", "exclude_classes", "exclude_ids"),
    )
)
register_bim_reader(
    BimReader(
        "mesh",
        tuple(sorted(MESH_SUFFIXES)),
        _read_mesh,
        fields=("include_classes", "exclude_classes", "exclude_ids", "units", "up_axis"),
        sidecars=_mesh_sidecars,
    )
)


def merge(meshes: list[ElementMesh]) -> ElementMesh:
    """Merge meshes into the first one's unit (those with an unknown unit are taken as-is)."""
    base = meshes[0]
    verts, faces, fe, ids, classes = [], [], [], [], []
    offset = 0
    for m in meshes:
        f = 1.0
        if base.metres_per_unit and m.metres_per_unit:
            f = m.metres_per_unit / base.metres_per_unit
        verts.append(m.vertices * f)
        faces.append(m.faces + offset)
        fe.append(m.face_element + len(ids))
        ids += m.element_ids
        classes += m.element_classes
        offset += len(m.vertices)
    return ElementMesh(
        np.vstack(verts),
        np.vstack(faces),
        np.concatenate(fe).astype(np.int32),
        ids,
        classes,
        base.units,
        base.metres_per_unit,
        [s for m in meshes for s in m.sources],
        base.up_axis,
    )


def check_geometry(mesh: ElementMesh, path: str | Path) -> None:
    """Refuse a mesh that cannot be aligned: no faces, non-finite vertices, bad indices, no area."""
    n_v = len(mesh.vertices)
    if len(mesh.faces) == 0 or n_v == 0:
        raise InputError(f"{path}: the BIM has no triangle faces; export the model's surfaces")
    bad = ~np.isfinite(mesh.vertices).all(axis=1)
    if bad.any():
        raise InputError(
            f"{path}: {int(bad.sum())} of {n_v} BIM vertices are not finite (NaN or inf); "
            "the export is broken: export it again"
        )
    if mesh.faces.min() < 0 or mesh.faces.max() >= n_v:
        raise InputError(f"{path}: BIM faces refer to vertices that do not exist; export it again")
    if not mesh_area(mesh.vertices, mesh.faces) > 0:
        raise InputError(
            f"{path}: the BIM's triangles have no surface area (every face is degenerate); export it again"
        )


class _ParsedCache:
    """The last parsed BIM files, keyed by content: the preflight parses them, the load-bim stage
    (hours later, same process) takes them instead of parsing again. One set is held at a time."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._entries: dict[tuple[str, ...], ElementMesh] = {}

    @staticmethod
    def key(path: Path, cfg: BimConfig) -> tuple[str, ...]:
        return bim_reader(path, cfg).cache_token(path, cfg)

    def get(self, key: tuple[str, ...]) -> ElementMesh | None:
        with self._lock:
            m = self._entries.get(key)
        return None if m is None else _copy(m)

    def put(self, keys: list[tuple[str, ...]], meshes: list[ElementMesh]) -> None:
        with self._lock:
            self._entries = dict(zip(keys, meshes))

    def clear(self) -> None:
        with self._lock:
            self._entries = {}


def _copy(m: ElementMesh) -> ElementMesh:
    return dataclasses.replace(
        m,
        vertices=m.vertices.copy(),
        faces=m.faces.copy(),
        face_element=m.face_element.copy(),
        element_ids=list(m.element_ids),
        element_classes=list(m.element_classes),
        sources=list(m.sources),
    )


_PARSED = _ParsedCache()


def read_bim_file(
    path: str | Path,
    cfg: BimConfig,
    *,
    max_zip_bytes: int = DEFAULT_MAX_ZIP_BYTES,
    max_zip_ratio: float = DEFAULT_MAX_ZIP_RATIO,
) -> ElementMesh:
    """Load, filter and check one BIM file with its reader (``bim_reader``). Pure: writes nothing."""
    p = _checked_path(path, cfg)
    reader = bim_reader(p, cfg)
    m = reader.read(p, cfg, ReadLimits(max_zip_bytes, max_zip_ratio), reader.settings(cfg))
    check_geometry(m, p)
    return m


def _checked_path(path: str | Path, cfg: BimConfig) -> Path:
    p = Path(path)
    bim_reader(p, cfg)  # an unsupported format is named before the file is looked for
    if not p.is_file():
        raise InputError(f"BIM file {p} does not exist; check the --bim path")
    return p


def read_bim_meshes(
    paths: list[str | Path],
    cfg: BimConfig,
    *,
    keep: bool = False,
    max_zip_bytes: int = DEFAULT_MAX_ZIP_BYTES,
    max_zip_ratio: float = DEFAULT_MAX_ZIP_RATIO,
) -> list[ElementMesh]:
    """Every file read by ``read_bim_file``, each taken from the parse cache when its content is unchanged.

    ``keep=True`` (the preflight) leaves the parsed meshes cached for the load-bim stage; otherwise
    the cache is emptied afterwards so the meshes do not outlive the stage that needed them."""
    if not paths:
        raise InputError("no BIM file given; pass --bim FILE (IFC, IFC-ZIP, OBJ, PLY, STL, GLB)")
    keys = [_ParsedCache.key(_checked_path(p, cfg), cfg) for p in paths]
    meshes = []
    for p, k in zip(paths, keys):
        m = _PARSED.get(k)
        if m is None:
            m = read_bim_file(p, cfg, max_zip_bytes=max_zip_bytes, max_zip_ratio=max_zip_ratio)
        else:
            m.sources = [str(p)]  # as this caller named it
        meshes.append(m)
    if keep:
        _PARSED.put(keys, [_copy(m) for m in meshes])
    else:
        _PARSED.clear()
    return meshes


def read_bim_files(
    paths: list[str | Path],
    cfg: BimConfig,
    *,
    keep: bool = False,
    max_zip_bytes: int = DEFAULT_MAX_ZIP_BYTES,
    max_zip_ratio: float = DEFAULT_MAX_ZIP_RATIO,
) -> ElementMesh:
    """Load, filter and check every file (``read_bim_meshes``), then merge. Pure: writes nothing."""
    return merge(
        read_bim_meshes(paths, cfg, keep=keep, max_zip_bytes=max_zip_bytes, max_zip_ratio=max_zip_ratio)
    )


def write_bim(mesh: ElementMesh, out_dir: Path) -> None:
    import trimesh

    out_dir.mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).export(str(out_dir / "bim.ply"))
    np.savez_compressed(
        out_dir / "mesh.npz", vertices=mesh.vertices, faces=mesh.faces, face_element=mesh.face_element
    )
    (out_dir / "elements.json").write_text(
        json.dumps(
            {
                "ids": mesh.element_ids,
                "classes": mesh.element_classes,
                "face_element": mesh.face_element.tolist(),
                "units": mesh.units,
                "alpha_cm_per_bim_unit": mesh.alpha_cm_per_unit,
                "sources": mesh.sources,
                "up_axis": mesh.up_axis,
            }
        )
    )


BIM_FILES: tuple[tuple[str, str], ...] = (
    ("mesh", "bim.ply"),
    ("npz", "mesh.npz"),
    ("elements", "elements.json"),
)
"""The files ``write_bim`` writes, by the key a ``BimArtifact`` names them under."""


def add_bim_files(art: BimArtifact, out_dir: Path) -> BimArtifact:
    """Name the files ``write_bim`` wrote into ``out_dir`` on ``art`` (the keys later stages read)."""
    for key, name in BIM_FILES:
        art.add_file(key, Path(out_dir) / name)
    return art


def load_bim(paths: list[str], cfg: BimConfig, run: RunFolder) -> BimArtifact:
    """Stage: read, filter and merge the BIM files into ``run/bim/`` and describe them."""
    t0 = time.perf_counter()
    mesh = read_bim_files([Path(p) for p in paths], cfg)
    with atomic_dir(run.root / "bim") as tmp:
        write_bim(mesh, tmp)
    out = run.root / "bim"
    art = BimArtifact(
        run_dir=str(run.root),
        sources=[str(Path(p).resolve()) for p in paths],
        units=mesh.units,
        alpha_cm_per_bim_unit=mesh.alpha_cm_per_unit,
        n_faces=len(mesh.faces),
        n_vertices=len(mesh.vertices),
        n_elements=len(mesh.element_ids),
        bounds=[mesh.vertices.min(0).tolist(), mesh.vertices.max(0).tolist()],
        up_axis=mesh.up_axis,
    )
    add_bim_files(art, out)
    classes: dict[str, int] = {}
    for c in mesh.element_classes:
        classes[c] = classes.get(c, 0) + 1
    art.summary = {"classes": classes, "area": float(mesh_area(mesh.vertices, mesh.faces))}
    art.wall_s = time.perf_counter() - t0
    return art


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    a = vertices[faces[:, 1]] - vertices[faces[:, 0]]
    b = vertices[faces[:, 2]] - vertices[faces[:, 0]]
    return float(0.5 * np.linalg.norm(np.cross(a, b), axis=1).sum())


def read_bim(bim: BimArtifact) -> ElementMesh:
    """The mesh a ``load_bim`` stage wrote (float64, with element ids), for later stages."""
    d = np.load(bim.path("npz"))
    el = json.loads(bim.path("elements").read_text())
    m_per_unit = metres_per_unit(bim.units)
    if m_per_unit is None and bim.alpha_cm_per_bim_unit is not None:
        m_per_unit = bim.alpha_cm_per_bim_unit / 100.0
    return ElementMesh(
        d["vertices"],
        d["faces"],
        d["face_element"],
        el["ids"],
        el["classes"],
        bim.units,
        m_per_unit,
        list(bim.sources),
        bim.up_axis,
    )


__all__ = [
    "BIM_READERS",
    "BimReader",
    "ReadLimits",
    "bim_reader",
    "check_geometry",
    "load_bim",
    "merge",
    "mesh_area",
    "metres_per_unit",
    "read_bim",
    "read_bim_file",
    "read_bim_files",
    "read_bim_meshes",
    "read_mesh_file",
    "register_bim_reader",
    "unit_name",
    "write_bim",
]


def run_bim_mesh_path(run_dir: str | Path) -> Path:
    """The load-bim stage's float64 mesh in a run folder (``bim/mesh.npz``)."""
    return Path(run_dir) / "bim" / "mesh.npz"


def load_mesh_npz(path: str | Path) -> trimesh.Trimesh:
    """``bim/mesh.npz`` (float64 vertices, int64 faces) as a ``trimesh.Trimesh``; the float32 ``bim.ply``
    is millimetres apart at georeferenced coordinates, so every reader of the BIM takes this one."""
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"BIM mesh {p} not found: run the BIM stage first (it writes bim/mesh.npz)")
    d = np.load(p)
    return trimesh.Trimesh(
        np.asarray(d["vertices"], np.float64), np.asarray(d["faces"], np.int64), process=False
    )
