"""Confidence of an alignment stage: does its pose explain the photos, and clearly better than another?

``assess`` turns a pose's verification terms (``bim_align.align.verify``), its margin over the best
materially different pose, and whether a known BIM up axis lands on the as-built up, into
``{"level": "high" | "low", "score", "margin", "reasons", "terms"}``. The level is low when any check
fails; ``reasons`` says which, in words a site engineer can act on (and, when high, what held).
The thresholds live in ``VerifyConfig`` and were calibrated on generator seeds below 1000.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from bim_align.align.config import VerifyConfig


def assess(terms: Mapping[str, float], cfg: VerifyConfig, margin: float | None = None,
           up_cos: float | None = None, notes: Sequence[str] = ()) -> dict[str, Any]:
    """The confidence record of one stage (see the module docstring). ``notes`` are added as reasons
    that make the level low (facts the caller found, e.g. the as-built up directions disagree)."""
    score = float(terms["score"])
    low: list[str] = []
    if score < cfg.min_score:
        low.append(f"verification score {score:.3f} is below {cfg.min_score:g}: the BIM at this pose does not "
                   "explain the observed depth")
    if terms["support"] < cfg.min_support:
        low.append(f"only {100 * terms['support']:.0f}% of the building's pixels have BIM depth agreeing with the "
                   f"observed depth (at least {100 * cfg.min_support:.0f}% expected)")
    if terms["violation"] > cfg.max_violation:
        low.append(f"{100 * terms['violation']:.0f}% of the BIM's pixels lie in front of what the cameras saw "
                   f"(space they saw through; at most {100 * cfg.max_violation:.0f}% expected)")
    if margin is not None and np.isfinite(margin) and margin < cfg.min_margin:
        low.append(f"a materially different pose explains the photos nearly as well (margin {margin:.3f} < "
                   f"{cfg.min_margin:g}): check the overlays")
    if up_cos is not None and up_cos < cfg.min_up_cos:
        ang = float(np.degrees(np.arccos(np.clip(up_cos, -1.0, 1.0))))
        low.append(f"the BIM's up axis lands {ang:.0f} deg from the reconstruction's up")
    low += list(notes)
    if low:
        reasons = low
    else:
        reasons = [f"verification score {score:.3f} >= {cfg.min_score:g}; depth support "
                   f"{100 * terms['support']:.0f}%, free-space violation {100 * terms['violation']:.0f}%"
                   + (f", margin {margin:.3f} over the next different pose" if margin is not None
                      and np.isfinite(margin) else "")]
    return {"level": "low" if low else "high", "score": score,
            "margin": None if margin is None or not np.isfinite(margin) else float(margin),
            "reasons": reasons, "terms": {k: float(v) for k, v in terms.items()}}


def up_cosine(T: np.ndarray, init_search: Mapping[str, Any]) -> float | None:
    """Cosine between the BIM's up mapped by ``T`` and the as-built up, when both are known (the BIM's
    declared or settled by its geometry, as the init stage recorded them), else None."""
    bim_up = init_search.get("bim_up") or {}
    sfm_up = (init_search.get("asbuilt_up") or {}).get("up")
    if not bim_up.get("sign_settled") or not bim_up.get("hypotheses") or sfm_up is None:
        return None
    from bim_align.align import sim3

    u = sim3.apply_rotation(np.asarray(T, np.float64), np.asarray(bim_up["hypotheses"][0], np.float64)[None])[0]
    return float(u @ np.asarray(sfm_up, np.float64))
