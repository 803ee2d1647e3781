"""Confidence of an alignment stage: does its pose explain the photos, and clearly better than another?

``assess`` turns a pose's verification terms (``bim_align.align.verify``), its margin over the best
materially different pose, and whether a known BIM up axis lands on the as-built up, into
``{"level": "high" | "low", "score", "margin", "reasons", "terms"}``. The level is low when any check
fails; ``reasons`` says which, in words a site engineer can act on (and, when high, what held).
The thresholds live in ``VerifyConfig`` and were calibrated on generator seeds below 1000.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from bim_align.align.config import VerifyConfig

if TYPE_CHECKING:
    from bim_align.align.verify import Verifier
    from bim_align.artifacts import AlignmentArtifact
    from bim_align.cameras import Camera
    from bim_align.run_folder import RunFolder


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


def stage_verifier(run: RunFolder, cameras: Mapping[str, Camera], V: np.ndarray, F: np.ndarray,
                    alignment: AlignmentArtifact) -> Verifier | None:
    """The init stage's yardstick (its config and seed, as recorded in ``init_search``) for this run folder's
    poses of the BIM mesh ``V``, ``F``; None without a building cloud or cameras."""
    import open3d as o3d

    from bim_align.align.config import InitConfig
    from bim_align.align.initial import make_verifier

    if not run.building_ply.is_file() or not cameras:
        return None
    A = np.asarray(o3d.io.read_point_cloud(str(run.building_ply)).points, np.float64)
    if len(A) < 10:
        return None
    search = alignment.init_search or {}
    icfg = InitConfig.model_validate(search["init_config"]) if isinstance(search.get("init_config"), dict) \
        else InitConfig()
    return make_verifier(run, cameras, V, F, A, search.get("ground_plane"), icfg, int(search.get("seed", 0)))


CHAINED_STAGES = ("init", "coarse", "fine")
"""The stages each of which starts from the one before (the ICP row is a peer, not in the chain)."""


def _chained_margin(margin: float | None, alignment: AlignmentArtifact, verification: Mapping[str, Any]
                    ) -> float | None:
    """A refinement stage's margin cannot exceed the ambiguity it inherited.

    Its own margin compares its *refined* pose with *unrefined* rivals, so it grows by refinement alone. Only a
    multi-start stage, which refined the rivals too, measures the ambiguity afresh (``multi_start_margin``);
    any other stage keeps the smallest margin of the stages before it.
    """
    fresh = verification.get("multi_start_margin")
    if fresh is not None:
        return float(fresh) if margin is None else min(float(margin), float(fresh))
    before = [c.get("margin") for k, c in (alignment.summary.get("stages_confidence") or {}).items()
              if k in CHAINED_STAGES and isinstance(c, Mapping) and c.get("margin") is not None]
    if not before:
        return margin
    inherited = min(float(m) for m in before)
    return inherited if margin is None else min(float(margin), inherited)


def up_disagreement(search: Mapping[str, Any]) -> list[str]:
    """The reason, if any, that the as-built up directions (ground plane, cameras) disagree: a fact of the
    initial stage that no refinement changes, so every stage reports it."""
    up = search.get("asbuilt_up") or {}
    if up.get("agree") is False and up.get("angle_deg") is not None:
        return [f"the ground plane and the cameras disagree on up by {float(up['angle_deg']):.0f} deg"]
    return []


def stage_confidence(terms: dict | None, T: np.ndarray, alignment: AlignmentArtifact, loss: float,
                      verification: dict) -> dict[str, Any]:
    """Confidence of a stage after the initial one: its verification ``terms`` at its pose ``T``, its margin
    over the best distinct initial candidate, the up check; ``loss`` (the photometric loss, when the stage
    has one) and what the stage did with its result (``verification``) are recorded with it."""
    from bim_align.align.config import InitConfig
    from bim_align.align.initial import distinct

    if terms is None:
        return {"level": "low", "score": None, "margin": None, "terms": {},
                "reasons": ["not verified: no building cloud or cameras to check the pose against"]}
    search = alignment.init_search or {}
    vcfg = InitConfig.model_validate(search["init_config"]).verify if isinstance(search.get("init_config"), dict) \
        else VerifyConfig()
    evidence = search.get("evidence") or {}
    if "centre" not in evidence:
        return assess(terms, vcfg, None, up_cosine(T, search))
    centre, scale = np.asarray(evidence["centre"], np.float64), float(evidence["scale"])
    others = [c.score for c in alignment.init_candidates if getattr(c, "matrix", None) is not None
              and getattr(c, "rival", True) and distinct(np.asarray(c.matrix, np.float64), T, centre, scale, vcfg)]
    margin = float(terms["score"] - max(others)) if others else None
    margin = _chained_margin(margin, alignment, verification)
    conf = assess(terms, vcfg, margin, up_cosine(T, search), up_disagreement(search))
    if verification.get("rejected_matrix") is not None:  # a fact to report; the start's own checks decide the level
        conf["reasons"].append("this stage's own result explained the photos worse than its start and was discarded")
    conf["photometric_loss"] = float(loss) if np.isfinite(loss) else None
    return conf
