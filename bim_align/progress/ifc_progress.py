"""``progress/progress.ifc``: the input IFC with each element's progress as a property set.

Every element of the model (``IfcElement`` with geometry, openings and other feature elements
aside) gets ``Pset_BimAlignProgress``: Status, VisibleFraction, SupportedFraction,
DeviationMedianCm, DeviationP95Cm, OffsetCm, PointCount and SurveyDate; elements the run did not
assess (filtered out by the BIM config) get Status ``not_assessed``. Written with ifcopenshell's
API (pset.add_pset / pset.edit_pset), so any IFC viewer shows it; a model that already carries the
set (a progress.ifc fed back in) has it updated in place. With a known georeference an
``IfcMapConversion`` is added (IFC4 and later; IFC2X3 has no such entity).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict

from bim_align.progress.status import ElementProgress

PSET_NAME = "Pset_BimAlignProgress"
NOT_ASSESSED = "not_assessed"


class MapConversion(BaseModel):
    """Where the BIM's origin lies in a projected CRS (the fields of IfcMapConversion)."""

    model_config = ConfigDict(extra="forbid")
    crs_name: str
    """The projected CRS, e.g. 'EPSG:28992'."""
    eastings: float
    northings: float
    orthogonal_height: float
    x_axis_abscissa: float = 1.0
    x_axis_ordinate: float = 0.0
    scale: float = 1.0


def pset_values(e: ElementProgress | None, survey_date: str) -> dict[str, Any]:
    """The property values of one element (None values are left out: IFC has no null property)."""
    if e is None:
        return {"Status": NOT_ASSESSED, "SurveyDate": survey_date}
    d = e.deviation_cm
    vals: dict[str, Any] = {
        "Status": e.status,
        "StatusReason": e.reason,
        "VisibleFraction": float(e.visible_fraction),
        "SupportedFraction": float(e.supported_fraction),
        "DeviationMedianCm": d.median,
        "DeviationP95Cm": d.p95,
        "OffsetCm": d.offset,
        "PointCount": int(e.n_points),
        "SurveyDate": survey_date,
    }
    return {k: v for k, v in vals.items() if v is not None}


def assembly_values(el, by_id: dict[str, ElementProgress], survey_date: str) -> dict[str, Any] | None:
    """The set of an element assessed only through its parts (``IfcRelAggregates``: a wall modelled as
    courses of ``IfcBuildingElementPart``), or None when none of its parts was assessed. Status: the
    parts' one status when the seen parts agree, else ``partial``; ``not_visible`` when none was seen."""
    parts = [o for rel in (getattr(el, "IsDecomposedBy", None) or []) for o in rel.RelatedObjects]
    recs = [by_id[p.GlobalId] for p in parts if getattr(p, "GlobalId", None) in by_id]
    if not recs:
        return None
    seen = {r.status for r in recs if r.status != "not_visible"}
    status = "not_visible" if not seen else seen.pop() if len(seen) == 1 else "partial"
    return {
        "Status": status,
        "PartsAssessed": len(recs),
        "PartsNotBuilt": sum(r.status == "not_built" for r in recs),
        "SurveyDate": survey_date,
    }


def _targets(f) -> list:
    return [
        el
        for el in f.by_type("IfcElement")
        if getattr(el, "Representation", None) is not None and not el.is_a("IfcFeatureElement")
    ]


def ensure_owner(f) -> None:
    """IFC2X3 needs an owner history on every rooted entity, which ifcopenshell's API builds from the
    model's first user and application: give a model that has none a bim-align user and application."""
    from ifcopenshell.api import owner

    if f.schema != "IFC2X3":
        return
    if not f.by_type("IfcPersonAndOrganization"):
        org = owner.add_organisation(f, identification="bim-align", name="bim-align")
        person = owner.add_person(f, identification="bim-align", family_name="bim-align", given_name="")
        owner.add_person_and_organisation(f, person=person, organisation=org)
    if not f.by_type("IfcApplication"):
        org = next(iter(f.by_type("IfcOrganization")))
        owner.add_application(
            f,
            application_developer=org,
            version=_version(),
            application_full_name="bim-align",
            application_identifier="bim-align",
        )


def _version() -> str:
    import bim_align

    return str(getattr(bim_align, "__version__", "0"))


def _add_map_conversion(f, mc: MapConversion) -> bool:
    import ifcopenshell.api.georeference

    if f.schema == "IFC2X3":
        return False
    if not f.by_type("IfcMapConversion"):
        ifcopenshell.api.georeference.add_georeferencing(f)
    ifcopenshell.api.georeference.edit_georeferencing(
        f,
        projected_crs={"Name": mc.crs_name},
        coordinate_operation={
            "Eastings": mc.eastings,
            "Northings": mc.northings,
            "OrthogonalHeight": mc.orthogonal_height,
            "XAxisAbscissa": mc.x_axis_abscissa,
            "XAxisOrdinate": mc.x_axis_ordinate,
            "Scale": mc.scale,
        },
    )
    return True


def write_progress_ifc(
    source: str | Path,
    out: str | Path,
    elements: Sequence[ElementProgress],
    survey_date: str,
    map_conversion: MapConversion | None = None,
    alignment_confidence: str | None = None,
) -> dict[str, Any]:
    """Write ``source`` with the progress property sets to ``out``; returns counts for the summary.

    ``alignment_confidence`` (high/low/unknown), when given, is written into every element's set as
    ``AlignmentConfidence``: a status measured under a low-confidence alignment is provisional."""
    import ifcopenshell.api.pset
    import ifcopenshell.util.element

    from bim_align.io.ifc import _open_ifc

    f = _open_ifc(Path(source))
    ensure_owner(f)
    by_id = {e.id: e for e in elements}
    targets = {el.GlobalId: el for el in _targets(f)}
    for gid in by_id:  # assessed products that are no IfcElement (e.g. a proxy) still get the set
        if gid not in targets:
            try:
                targets[gid] = f.by_guid(gid)
            except RuntimeError:
                continue  # an element of another merged source file
    n_assessed = 0
    for gid, el in targets.items():
        rec = by_id.get(gid)
        vals = pset_values(rec, survey_date) if rec is not None else assembly_values(el, by_id, survey_date)
        n_assessed += vals is not None
        existing = ifcopenshell.util.element.get_psets(el, psets_only=True).get(PSET_NAME)
        pset = (
            f.by_id(existing["id"])
            if existing
            else ifcopenshell.api.pset.add_pset(f, product=el, name=PSET_NAME)
        )
        props = vals or pset_values(None, survey_date)
        if alignment_confidence is not None:
            props = {**props, "AlignmentConfidence": alignment_confidence}
        ifcopenshell.api.pset.edit_pset(f, pset=pset, properties=props)
    georeferenced = _add_map_conversion(f, map_conversion) if map_conversion is not None else False
    f.write(str(out))
    return {
        "elements_with_pset": len(targets),
        "assessed": n_assessed,
        "not_assessed": len(targets) - n_assessed,
        "map_conversion": georeferenced,
        "schema": f.schema,
    }
