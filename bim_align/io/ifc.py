"""IFC and IFC-ZIP to triangles with per-triangle element GlobalId and IFC class (ifcopenshell).

Geometry comes from ifcopenshell's geometry iterator with world coordinates and openings cut
(the iterator's default ``disable-opening-subtractions = False``). The iterator returns metres
whatever the file's length unit; we multiply by ``1 / unit_scale`` so the mesh stays in the file's
own unit (millimetres for the Schependomlaan files), as the project keeps the BIM in its units and
``alpha`` (cm per BIM unit) converts.

Class and id filters are applied *before* triangulation (the iterator's ``include`` list), so an
excluded element costs nothing.
"""

from __future__ import annotations

import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bim_align.errors import InputError

# Metres per unit -> the unit names the project uses (ARCHITECTURE: "units": {"bim": "mm"}).
_UNIT_NAMES = {1.0: "m", 0.1: "dm", 0.01: "cm", 0.001: "mm", 0.3048: "ft", 0.0254: "in"}


def unit_name(metres_per_unit: float) -> str:
    for scale, name in _UNIT_NAMES.items():
        if abs(metres_per_unit / scale - 1.0) < 1e-6:
            return name
    return f"{metres_per_unit:g} m"


@dataclass
class ElementMesh:
    """A triangle mesh whose faces know which BIM element they belong to."""

    vertices: np.ndarray
    """[V,3] float64 in ``units``."""
    faces: np.ndarray
    """[F,3] int64 vertex indices."""
    face_element: np.ndarray
    """[F] int32 index into ``element_ids``."""
    element_ids: list[str] = field(default_factory=list)
    """Element GlobalIds (or mesh node names)."""
    element_classes: list[str] = field(default_factory=list)
    """IFC class (or a mesh's node/geometry name) per element."""
    units: str = "unknown"
    metres_per_unit: float | None = None
    """Length of one unit in metres, when known."""
    sources: list[str] = field(default_factory=list)
    up_axis: str | None = None
    """'z', 'y', '-y', ... when known (IFC: z)."""

    @property
    def alpha_cm_per_unit(self) -> float | None:
        return None if self.metres_per_unit is None else 100.0 * self.metres_per_unit


STEP_END = b"END-ISO-10303-21;"
DEFAULT_MAX_ZIP_BYTES = 2_000_000_000
"""The default of ``InputConfig.max_zip_uncompressed_mb`` (2 GB)."""
DEFAULT_MAX_ZIP_RATIO = 100.0
"""The default of ``InputConfig.max_zip_ratio``: IFC text compresses 5-20x, a zip bomb 1000x."""
_TAIL_BYTES = 4096


def check_step_complete(path: Path, shown: Path | None = None) -> None:
    """Refuse a STEP (.ifc) file that does not end with ``END-ISO-10303-21;``: it was cut off.

    ifcopenshell opens a truncated file without a word and yields the elements before the cut."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        f.seek(max(0, size - _TAIL_BYTES))
        tail = f.read()
    if STEP_END not in tail:
        raise InputError(
            f"{shown or path}: the IFC file is truncated (it does not end with "
            f"{STEP_END.decode()}, {size} bytes); copy or export it again"
        )


def _extract_capped(
    z: zipfile.ZipFile, info: zipfile.ZipInfo, dest: Path, path: Path, max_bytes: int, max_ratio: float
) -> Path:
    """Extract one entry, refusing a zip bomb from its header first and counting bytes while writing
    (a forged header cannot make it write more than ``max_bytes``)."""
    ratio = info.file_size / max(info.compress_size, 1)
    if info.file_size > max_bytes or ratio > max_ratio:
        raise InputError(
            f"{path}: {info.filename} would unpack to {info.file_size / 1e6:.0f} MB "
            f"({ratio:.0f}x its compressed size); the limits are {max_bytes / 1e6:g} MB and "
            f"{max_ratio:g}x (inputs.max_zip_uncompressed_mb, inputs.max_zip_ratio)"
        )
    out = dest / "model.ifc"
    written = 0
    with z.open(info) as src, open(out, "wb") as dst:
        while chunk := src.read(1 << 20):
            written += len(chunk)
            if written > max_bytes:
                raise InputError(
                    f"{path}: {info.filename} unpacks to more than {max_bytes / 1e6:g} MB "
                    "(inputs.max_zip_uncompressed_mb); its zip header understates it"
                )
            dst.write(chunk)
    return out


def _open_ifc(
    path: Path, max_zip_bytes: int = DEFAULT_MAX_ZIP_BYTES, max_zip_ratio: float = DEFAULT_MAX_ZIP_RATIO
):
    import ifcopenshell

    try:
        if path.suffix.lower() == ".ifczip" or zipfile.is_zipfile(path):
            with zipfile.ZipFile(path) as z:
                infos = [i for i in z.infolist() if i.filename.lower().endswith(".ifc")]
                if not infos:
                    raise InputError(f"{path}: the IFC-ZIP holds no .ifc file (it has {z.namelist()[:5]})")
                with tempfile.TemporaryDirectory() as tmp:
                    inner = _extract_capped(z, infos[0], Path(tmp), path, max_zip_bytes, max_zip_ratio)
                    check_step_complete(inner, shown=Path(f"{path}!{infos[0].filename}"))
                    return ifcopenshell.open(str(inner))
        check_step_complete(path)
        return ifcopenshell.open(str(path))
    except InputError:
        raise
    except Exception as e:  # ifcopenshell raises its own and RuntimeError types on bad files
        raise InputError(
            f"{path}: not a readable IFC file ({type(e).__name__}: {e}); "
            "export it again as IFC2X3/IFC4 STEP or IFC-ZIP"
        ) from e


def _is_class(entity, classes: list[str]) -> bool:
    return any(entity.is_a(c) for c in classes)


def read_ifc(
    path: str | Path,
    include_classes: list[str] | None = None,
    exclude_classes: list[str] | None = None,
    exclude_ids: list[str] | None = None,
    num_threads: int = 1,
    cut_openings: bool = True,
    max_zip_bytes: int = DEFAULT_MAX_ZIP_BYTES,
    max_zip_ratio: float = DEFAULT_MAX_ZIP_RATIO,
) -> ElementMesh:
    """Triangulate one IFC / IFC-ZIP file in its own length unit, keeping element id and class per face.

    ``include_classes`` (empty: all) and ``exclude_classes`` match subclasses too (``IfcWall``
    includes ``IfcWallStandardCase``). ``cut_openings=False`` keeps walls and slabs uncut (only for
    diagnostics: the as-built has the holes). Raises ``InputError`` naming the file when it does not parse,
    is truncated, is a zip bomb (``max_zip_bytes``, ``max_zip_ratio``), when the geometry iterator
    fails, or when nothing with geometry is left after filtering.
    """
    import ifcopenshell.geom
    import ifcopenshell.util.unit

    path = Path(path)
    if not path.is_file():
        raise InputError(f"BIM file {path} does not exist; check the --bim path")
    f = _open_ifc(path, max_zip_bytes, max_zip_ratio)
    m_per_unit = float(ifcopenshell.util.unit.calculate_unit_scale(f))
    exclude_ids_set = set(exclude_ids or [])
    products = [p for p in f.by_type("IfcProduct") if getattr(p, "Representation", None) is not None]
    n_all = len(products)
    if include_classes:
        products = [p for p in products if _is_class(p, include_classes)]
    if exclude_classes:
        products = [p for p in products if not _is_class(p, exclude_classes)]
    products = [p for p in products if p.GlobalId not in exclude_ids_set]
    if not products:
        raise InputError(
            f"{path}: no element with geometry is left after the filters "
            f"(include={include_classes}, exclude={exclude_classes}, {len(exclude_ids_set)} excluded ids; "
            f"{n_all} elements before); relax the filters"
        )

    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    settings.set("disable-opening-subtractions", not cut_openings)
    verts, faces, face_el = [], [], []
    ids: list[str] = []
    classes: list[str] = []
    offset = 0
    to_units = 1.0 / m_per_unit  # the iterator works in metres
    try:
        it = ifcopenshell.geom.iterator(settings, f, max(1, num_threads), include=products)
        if it.initialize():
            while True:
                shape = it.get()
                g = shape.geometry
                v = np.asarray(g.verts, dtype=np.float64).reshape(-1, 3) * to_units
                fa = np.asarray(g.faces, dtype=np.int64).reshape(-1, 3)
                if len(fa):
                    verts.append(v)
                    faces.append(fa + offset)
                    face_el.append(np.full(len(fa), len(ids), dtype=np.int32))
                    ids.append(str(shape.guid))
                    classes.append(str(shape.type))
                    offset += len(v)
                if not it.next():
                    break
    except Exception as e:  # the iterator raises RuntimeError (and its own types) on broken geometry
        raise InputError(
            f"{path}: ifcopenshell's geometry iterator failed after {len(ids)} of {len(products)} "
            f"elements ({type(e).__name__}: {e}); repair or export the model again"
        ) from e
    if not faces:
        raise InputError(
            f"{path}: the IFC parsed but produced no triangles ({len(products)} elements); "
            "check that it holds 3D body representations"
        )
    return ElementMesh(
        np.vstack(verts),
        np.vstack(faces),
        np.concatenate(face_el),
        ids,
        classes,
        unit_name(m_per_unit),
        m_per_unit,
        [str(path)],
        up_axis="z",
    )
