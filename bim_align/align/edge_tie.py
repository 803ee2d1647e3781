"""The BIM's edges in the photos break a near tie between initial candidates the depth cannot tell apart.

The verification scores a pose by the observed depth and silhouettes at a coarse resolution (80 px wide),
which is blind to a near-symmetric BIM's half turns: a facade-only BIM seen from its back or upside
down fills the same silhouette and the same depth to within the dense cloud's noise (tuning zoo 2: the
four half turns scored 1.001-1.022, the right one third). Its feature edges are not symmetric: window
reveals set back from the face, a parapet on top, a plinth at the foot draw lines in the photos at
different places under each turn. So where the verification's margin is below ``verify.min_margin``, each
tied candidate is polished by the model-based edge fit (``edge_fit.fit_edges``) on a few photos, and the
one whose robust edge cost ends clearly lowest (``init.edge_tie_min_gain``) is taken; otherwise the
verification's choice stands. Pure: photos in, record out; ``initial.run_initial`` decides.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bim_align.align.config import EdgeFitConfig
from bim_align.align.edge_fit import EdgeView, edge_samples, edge_views, fit_edges
from bim_align.align.views import load_views
from bim_align.cameras import Camera

TIE_FIT = EdgeFitConfig(iterations=4, blur_sigma_px=1.0, peak_ratio=1.0, interpolation="linear")
"""The edge fit the tie-break polishes each tied candidate with: the settings ``init.edge_tie_min_gain`` was
measured with (linear interpolation too: the polish's Lanczos default came after). It compares candidates
rather than polishing the result, and the polish's defaults (20 iterations a radius) made it 10 x slower on
tuning zoo 2 (154 s for its 4 candidates) for the same choice."""


def tie_views(
    cameras: Mapping[str, Camera], image_dir: str | Path, n_views: int, long_side: int, blur_sigma_px: float
) -> list[EdgeView]:
    """Photo gradients of ``n_views`` registered photos spread evenly over the survey (name order), at a long
    side of at most ``long_side``; no depth (the dense depth of the priors stage does not exist yet)."""
    names = sorted(cameras)
    if len(names) > n_views:
        names = [names[int(i)] for i in np.linspace(0, len(names) - 1, n_views).round()]
    views, _ = load_views(dict(cameras), image_dir, None, None, names=names, max_long_side=long_side)
    return edge_views(views, blur_sigma_px)


def edge_tie_break(
    vertices: np.ndarray,
    faces: np.ndarray,
    poses: Sequence[tuple[int, np.ndarray]],
    views: list[EdgeView],
    cfg: EdgeFitConfig,
    min_gain: float,
) -> dict[str, Any]:
    """Each ``(candidate index, BIM->SfM matrix)`` of ``poses`` (the verification's choice first) edge-fitted
    from its pose; the record's ``chosen`` is the one whose final robust cost is lower than every other's by
    at least ``min_gain`` (relative), else the first. ``gain`` is that relative lead."""
    t0 = time.perf_counter()
    V = np.asarray(vertices, np.float64)
    S = edge_samples(V, faces, cfg)
    rows = []
    for index, T in poses:
        T_fit, rec = fit_edges(V, faces, np.asarray(T, np.float64), views, cfg, S)
        rows.append(
            {
                "index": int(index),
                "cost_start": float(rec["cost_start"]),
                "cost": float(rec["cost_result"]),
                "matched_share": float(rec["matched_share"]),
                "shift_px": float(rec["shift_px"]),
                "finite": bool(np.isfinite(T_fit).all()),
            }
        )
    ok = [r for r in rows if r["finite"] and np.isfinite(r["cost"])]
    order = sorted(ok, key=lambda r: r["cost"])
    gain = float("nan")
    chosen = int(poses[0][0])
    if len(order) >= 2 and order[1]["cost"] > 0:
        gain = float((order[1]["cost"] - order[0]["cost"]) / order[1]["cost"])
        if gain >= min_gain:
            chosen = order[0]["index"]
    return {
        "candidates": rows,
        "chosen": chosen,
        "changed": chosen != int(poses[0][0]),
        "gain": gain,
        "min_gain": float(min_gain),
        "views": len(views),
        "samples": len(S.points),
        "wall_s": round(time.perf_counter() - t0, 3),
    }
