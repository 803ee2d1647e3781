"""One builder of tiny IFC files for tests, written with ifcopenshell's API (no shared data needed).

The model: a project in millimetres (or another SI prefix) with site > building > storey, ``n_walls``
IfcWalls 5 m long, 3 m high and 0.2 m thick, 3 m apart along x, and optionally an IfcSlab 0.3 m
thick under them. Sizes are given in metres; ifcopenshell converts them to the file's unit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

WALL_LENGTH_M, WALL_HEIGHT_M, WALL_THICKNESS_M, WALL_PITCH_M = 5.0, 3.0, 0.2, 3.0
SLAB_DEPTH_M = 0.3
_PREFIX_M = {None: 1.0, "MILLI": 0.001, "CENTI": 0.01, "DECI": 0.1}


@dataclass(frozen=True)
class TinyIfc:
    """What a test can check a reader against."""

    path: Path
    metres_per_unit: float
    n_walls: int
    ids: dict[str, str] = field(default_factory=dict)
    """element name -> GlobalId"""
    classes: dict[str, str] = field(default_factory=dict)
    """element name -> IFC class"""

    def slab_extent_m(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) corners of the slab in metres."""
        return (
            np.array([-0.5, -0.5, -SLAB_DEPTH_M]),
            np.array([WALL_PITCH_M * (self.n_walls - 1) + WALL_LENGTH_M + 0.5, WALL_THICKNESS_M + 0.5, 0.0]),
        )


def write_tiny_ifc(
    path: Path, n_walls: int = 3, slab: bool = True, prefix: str | None = "MILLI", schema: str = "IFC4"
) -> TinyIfc:
    """Write the model described in the module docstring to ``path`` and say what is in it."""
    import ifcopenshell.api.aggregate
    import ifcopenshell.api.context
    import ifcopenshell.api.geometry
    import ifcopenshell.api.project
    import ifcopenshell.api.root
    import ifcopenshell.api.spatial
    import ifcopenshell.api.unit

    api = ifcopenshell.api
    f = api.project.create_file(version=schema)
    proj = api.root.create_entity(f, ifc_class="IfcProject", name="tiny")
    length = api.unit.add_si_unit(f, unit_type="LENGTHUNIT", prefix=prefix)
    api.unit.assign_unit(f, units=[length])
    model = api.context.add_context(f, context_type="Model")
    body = api.context.add_context(
        f, context_type="Model", context_identifier="Body", target_view="MODEL_VIEW", parent=model
    )
    site = api.root.create_entity(f, ifc_class="IfcSite", name="site")
    building = api.root.create_entity(f, ifc_class="IfcBuilding", name="building")
    storey = api.root.create_entity(f, ifc_class="IfcBuildingStorey", name="level 0")
    api.aggregate.assign_object(f, relating_object=proj, products=[site])
    api.aggregate.assign_object(f, relating_object=site, products=[building])
    api.aggregate.assign_object(f, relating_object=building, products=[storey])

    elements = []
    for i in range(n_walls):
        w = api.root.create_entity(f, ifc_class="IfcWall", name=f"w{i}")
        m = np.eye(4)
        m[0, 3] = WALL_PITCH_M * i
        api.geometry.edit_object_placement(f, product=w, matrix=m)
        rep = api.geometry.add_wall_representation(
            f, context=body, length=WALL_LENGTH_M, height=WALL_HEIGHT_M, thickness=WALL_THICKNESS_M
        )
        api.geometry.assign_representation(f, product=w, representation=rep)
        elements.append(w)
    info = TinyIfc(Path(path), _PREFIX_M[prefix], n_walls)
    if slab:
        s = api.root.create_entity(f, ifc_class="IfcSlab", name="slab")
        lo, hi = info.slab_extent_m()
        m = np.eye(4)
        m[:3, 3] = [lo[0], lo[1], lo[2]]
        api.geometry.edit_object_placement(f, product=s, matrix=m)
        w, d = hi[0] - lo[0], hi[1] - lo[1]
        rep = api.geometry.add_slab_representation(
            f, context=body, depth=SLAB_DEPTH_M, polyline=[(0.0, 0.0), (w, 0.0), (w, d), (0.0, d)]
        )
        api.geometry.assign_representation(f, product=s, representation=rep)
        elements.append(s)
    api.spatial.assign_container(f, relating_structure=storey, products=elements)
    f.write(str(path))
    info.ids.update({e.Name: e.GlobalId for e in elements})
    info.classes.update({e.Name: e.is_a() for e in elements})
    return info
