"""``progress/elements.json`` and ``progress/elements.csv``: one record per BIM element.

``elements.json`` is ``{"survey_date", "units", "tolerances", "counts", "elements": [records]}``;
a record is an ``ElementProgress`` (id, name, ifc_class, storey, status, visible_fraction,
supported_fraction, free_space_fraction, deviation_cm {median, p95, offset, offset_vector}, n_points, n_samples,
distinct_fraction, silhouette_fraction, bleed_band_fraction, reason).
The CSV has the same records flattened, one row per element.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bim_align.progress.status import STATUSES, ElementProgress

CSV_COLUMNS = (
    "id",
    "name",
    "ifc_class",
    "storey",
    "status",
    "visible_fraction",
    "supported_fraction",
    "free_space_fraction",
    "deviation_median_cm",
    "deviation_p95_cm",
    "offset_cm",
    "offset_x_cm",
    "offset_y_cm",
    "offset_z_cm",
    "n_points",
    "n_samples",
    "distinct_fraction",
    "reason",
    "silhouette_fraction",
    "bleed_band_fraction",
)


def status_counts(elements: Sequence[ElementProgress]) -> dict[str, int]:
    counts = dict.fromkeys(STATUSES, 0)
    for e in elements:
        counts[e.status] += 1
    return counts


def write_elements_json(path: str | Path, elements: Sequence[ElementProgress], meta: dict[str, Any]) -> None:
    doc = {
        **meta,
        "counts": status_counts(elements),
        "elements": [e.model_dump(mode="json") for e in elements],
    }
    Path(path).write_text(json.dumps(doc, indent=1))


def read_elements_json(path: str | Path) -> tuple[list[ElementProgress], dict[str, Any]]:
    """(records, the rest of the document)."""
    doc = json.loads(Path(path).read_text())
    return [ElementProgress.model_validate(r) for r in doc.pop("elements")], doc


def csv_row(e: ElementProgress) -> dict[str, Any]:
    d = e.deviation_cm
    vec = d.offset_vector or [None, None, None]
    return {
        "id": e.id,
        "name": e.name,
        "ifc_class": e.ifc_class,
        "storey": e.storey,
        "status": e.status,
        "visible_fraction": e.visible_fraction,
        "supported_fraction": e.supported_fraction,
        "free_space_fraction": e.free_space_fraction,
        "deviation_median_cm": d.median,
        "deviation_p95_cm": d.p95,
        "offset_cm": d.offset,
        "offset_x_cm": vec[0],
        "offset_y_cm": vec[1],
        "offset_z_cm": vec[2],
        "n_points": e.n_points,
        "n_samples": e.n_samples,
        "distinct_fraction": e.distinct_fraction,
        "reason": e.reason,
        "silhouette_fraction": e.silhouette_fraction,
        "bleed_band_fraction": e.bleed_band_fraction,
    }


def write_elements_csv(path: str | Path, elements: Sequence[ElementProgress]) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(CSV_COLUMNS))
        w.writeheader()
        for e in elements:
            w.writerow({k: ("" if v is None else v) for k, v in csv_row(e).items()})
