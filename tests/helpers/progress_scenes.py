"""Per-element progress of a scene of named boxes (BIM frame = SfM frame, metres, alpha 100 cm)."""

from __future__ import annotations

import numpy as np

from bim_align.cameras import Camera
from bim_align.progress.assess import assess_elements
from bim_align.progress.config import ProgressConfig
from bim_align.progress.elements import ElementInfo
from bim_align.progress.status import ElementProgress
from helpers.geometry import element_boxes


def box_statuses(
    boxes: dict[str, tuple],
    cams: list[Camera],
    depth: dict[str, np.ndarray],
    cloud: np.ndarray,
    spacing: float,
    **cfg,
) -> dict[str, ElementProgress]:
    """Name -> record of each box of ``boxes`` (name -> (lo, hi)) surveyed by ``cams`` with these depth
    maps and as-built cloud; ``cfg``: progress config fields (20,000 samples unless given)."""
    names = list(boxes)
    V, F, fe = element_boxes([boxes[n] for n in names])
    infos = [ElementInfo(id=n, name=n, ifc_class=None, storey=None) for n in names]
    conf = ProgressConfig(**{"n_samples": 20_000, **cfg})
    res = assess_elements(V, F, fe, infos, np.eye(4), cams, cloud, 100.0, conf, depth.get, spacing)
    return {e.id: e for e in res.elements}
