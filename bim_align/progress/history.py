"""Progress over time: how element statuses changed between two surveys of one site."""

from __future__ import annotations

from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict

from bim_align.progress.status import ElementProgress


class StatusChange(BaseModel):
    """One element whose status differs from the previous survey's."""

    model_config = ConfigDict(extra="forbid")
    id: str
    name: str | None = None
    ifc_class: str | None = None
    storey: str | None = None
    before: str | None
    """Its status in the previous survey (None: the element was not in that survey's BIM)."""
    after: str | None
    """Its status now (None: the element left the BIM)."""


def status_changes(
    previous: Sequence[ElementProgress], current: Sequence[ElementProgress]
) -> list[StatusChange]:
    """Elements whose status changed, in the current survey's order (then those that left the BIM)."""
    before = {r.id: r for r in previous}
    now = {r.id: r for r in current}
    out = []
    for r in current:
        old = before.get(r.id)
        if old is None or old.status != r.status:
            out.append(
                StatusChange(
                    id=r.id,
                    name=r.name,
                    ifc_class=r.ifc_class,
                    storey=r.storey,
                    before=None if old is None else old.status,
                    after=r.status,
                )
            )
    for r in previous:
        if r.id not in now:
            out.append(
                StatusChange(
                    id=r.id, name=r.name, ifc_class=r.ifc_class, storey=r.storey, before=r.status, after=None
                )
            )
    return out
