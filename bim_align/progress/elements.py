"""Who each BIM element is: id, name, class and storey, for the progress records.

``bim/elements.json`` (written by ``bim_align.io.bim``) keeps per element only its id and class.
For IFC sources the name and the storey are looked up in the source files by GlobalId; mesh
elements are named by their scene node (a synthetic survey's sidecar gives IFC classes).
When ``elements.json`` carries ``names``/``storeys`` lists itself, those are used as they are.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from bim_align.artifacts import BimArtifact
from bim_align.io.bim import IFC_SUFFIXES


@dataclass(frozen=True)
class ElementInfo:
    id: str
    """IFC GlobalId, or the mesh node name."""
    name: str | None
    ifc_class: str | None
    storey: str | None


def _ifc_lookup(sources: list[str]) -> dict[str, tuple[str | None, str, str | None]]:
    """GlobalId -> (Name, class, storey name) over every IFC source file."""
    import ifcopenshell.util.element

    from bim_align.io.ifc import _open_ifc

    out: dict[str, tuple[str | None, str, str | None]] = {}
    for src in sources:
        p = Path(src)
        if p.suffix.lower() not in IFC_SUFFIXES or not p.is_file():
            continue
        f = _open_ifc(p)
        for el in f.by_type("IfcProduct"):
            storey = ifcopenshell.util.element.get_container(el, ifc_class="IfcBuildingStorey")
            out[el.GlobalId] = (
                el.Name,
                el.is_a(),
                None if storey is None else (storey.Name or storey.GlobalId),
            )
    return out


def element_infos(bim: BimArtifact) -> list[ElementInfo]:
    """One ElementInfo per element of the loaded BIM, in ``elements.json`` order."""
    data = json.loads(bim.path("elements").read_text())
    ids = [str(i) for i in data["ids"]]
    classes = [str(c) for c in data.get("classes", [None] * len(ids))]
    names = data.get("names")
    storeys = data.get("storeys")
    ifc = _ifc_lookup(list(bim.sources)) if (names is None or storeys is None) else {}
    out = []
    for k, eid in enumerate(ids):
        if eid in ifc:
            name, cls, storey = ifc[eid]
        else:
            # Mesh elements: the loader's "class" is an IFC class only for a synthetic sidecar.
            cls = classes[k] if classes[k].startswith("Ifc") else None
            name = None if cls else classes[k]
            storey = None
        if names is not None:
            name = names[k]
        if storeys is not None:
            storey = storeys[k]
        out.append(ElementInfo(eid, name or None, cls, storey))
    return out
