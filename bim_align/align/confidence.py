"""Confidence of an alignment stage: does its pose explain the photos, and clearly better than another?

``assess`` turns a pose's verification terms (``bim_align.align.verify``), its margin over the best
materially different pose, and whether a known BIM up axis lands on the as-built up, into
``{"level": "high" | "low", "score", "margin", "reasons", "terms"}``. The level is low when any check
fails; ``reasons`` says which, in words a site engineer can act on (and, when high, what held).
The thresholds live in ``VerifyConfig`` and were calibrated on generator seeds below 1000.

The verification works at 80 pixels across: it catches a wrong pose, not a biased sub-pixel one. The final
(fine) stage therefore also gets ``subpixel_checks`` on ``trust_facts``: clutter in front of the BIM, the
refined masks' agreement with it (``priors/summary.json``), and how far (in the photos) and how much (in
scale) the fine stage moved its ICP-polished start. Each record lists the checks that fired (``fired``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from bim_align.align.config import VerifyConfig
from bim_align.cameras import mean_diagonal_px

if TYPE_CHECKING:
    from bim_align.align.verify import Verifier
    from bim_align.artifacts import AlignmentArtifact
    from bim_align.cameras import Camera
    from bim_align.run_folder import RunFolder


def views_agree(t: float | None, bar: float | None) -> bool:
    """Whether a per-view comparison (``verify.view_consistency``'s paired ``t``) settles a doubt: ``t`` at
    least ``bar`` (``VerifyConfig.min_margin_t``, ``refine_shift_t``; None: nothing settles it)."""
    return bar is not None and t is not None and bool(np.isfinite(t)) and t >= bar


def assess(
    terms: Mapping[str, float],
    cfg: VerifyConfig,
    margin: float | None = None,
    up_cos: float | None = None,
    notes: Sequence[str] = (),
    fired: Sequence[str] = (),
    margin_views: Mapping[str, float | None] | None = None,
    edges_prefer_rival: bool = False,
) -> dict[str, Any]:
    """The confidence record of one stage (see the module docstring). ``notes`` are added as reasons
    that make the level low (facts the caller found, e.g. the as-built up directions disagree), ``fired``
    the names of the checks behind them. The record's ``fired`` lists every check that made it low.
    ``margin_views`` (``verify.view_consistency`` of the pose over the rival that gives the margin) lets a
    small positive margin pass when every view agrees on it (``cfg.min_margin_t``), unless the initial stage's
    edge tie-break fitted a tied rival's edges better (``edges_prefer_rival``): independent evidence that
    contradicts the views is no consistency."""
    score = float(terms["score"])
    low: list[str] = []
    names: list[str] = []
    if score < cfg.min_score:
        names.append("score")
        low.append(
            f"verification score {score:.3f} is below {cfg.min_score:g}: the BIM at this pose does not "
            "explain the observed depth"
        )
    if terms["support"] < cfg.min_support:
        names.append("support")
        low.append(
            f"only {100 * terms['support']:.0f}% of the building's pixels have BIM depth agreeing with the "
            f"observed depth (at least {100 * cfg.min_support:.0f}% expected)"
        )
    if terms["violation"] > cfg.max_violation:
        names.append("violation")
        low.append(
            f"{100 * terms['violation']:.0f}% of the BIM's pixels lie in front of what the cameras saw "
            f"(space they saw through; at most {100 * cfg.max_violation:.0f}% expected)"
        )
    consistent = ""
    if margin is not None and np.isfinite(margin) and margin < cfg.min_margin:
        t = None if margin_views is None else margin_views.get("t")
        if margin > 0 and views_agree(t, cfg.min_margin_t) and not edges_prefer_rival:
            consistent = (
                f", small but consistent over the views (better in {int(margin_views['wins'])} of "
                f"{int(margin_views['views'])} views, t {t:.1f} >= {cfg.min_margin_t:g})"
            )
        else:
            names.append("margin")
            low.append(
                f"a materially different pose explains the photos nearly as well (margin {margin:.3f} < "
                f"{cfg.min_margin:g}"
                + (
                    f"; better in {int(margin_views['wins'])} of {int(margin_views['views'])} views, t {t:.1f}"
                    if t is not None and np.isfinite(t)
                    else ""
                )
                + ("; the photos' edges fit a tied rival better" if edges_prefer_rival else "")
                + "): check the overlays"
            )
    if up_cos is not None and up_cos < cfg.min_up_cos:
        ang = float(np.degrees(np.arccos(np.clip(up_cos, -1.0, 1.0))))
        names.append("up_axis")
        low.append(f"the BIM's up axis lands {ang:.0f} deg from the reconstruction's up")
    low += list(notes)
    names += list(fired) if fired else (["notes"] if notes else [])
    if low:
        reasons = low
    else:
        reasons = [
            f"verification score {score:.3f} >= {cfg.min_score:g}; depth support "
            f"{100 * terms['support']:.0f}%, free-space violation {100 * terms['violation']:.0f}%"
            + (
                f", margin {margin:.3f} over the next different pose{consistent}"
                if margin is not None and np.isfinite(margin)
                else ""
            )
        ]
    return {
        "level": "low" if low else "high",
        "score": score,
        "margin": None if margin is None or not np.isfinite(margin) else float(margin),
        **({"margin_views": dict(margin_views)} if margin_views is not None else {}),
        "reasons": reasons,
        "fired": names,
        "terms": {k: float(v) for k, v in terms.items()},
    }


def pose_shift_px(T_a: np.ndarray, T_b: np.ndarray, points: np.ndarray, cameras: Sequence[Camera]) -> float:
    """How far, in pixels, pose ``T_b`` moves what pose ``T_a`` puts at ``points`` (SfM frame, e.g. the
    building cloud): per camera the RMS displacement of the points in front of it and inside the image,
    then the mean over the cameras that see at least 10 (NaN when none does)."""
    from bim_align.align import sim3

    X = np.asarray(points, np.float64)
    Y = sim3.apply(np.asarray(T_b, np.float64) @ sim3.invert_sim3(np.asarray(T_a, np.float64)), X)
    per_view = []
    for cam in cameras:
        uv, z = cam.project(X)
        uv2, z2 = cam.project(Y)
        ok = (
            (z > 0)
            & (z2 > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < cam.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < cam.height)
        )
        if ok.sum() >= 10:
            per_view.append(float(np.sqrt(np.mean(np.sum((uv2[ok] - uv[ok]) ** 2, 1)))))
    return float(np.mean(per_view)) if per_view else float("nan")


FINAL_STAGE = "fine"
"""The stage whose result is meant to be sub-pixel: the one the sub-pixel trust checks apply to."""


def read_mask_agreement(run: RunFolder) -> dict[str, float] | None:
    """The refined masks' agreement with the BIM (``priors/summary.json``, written by the priors stage):
    the median and lowest per-view IoU of M0 with M1, the share of views whose M0 was not trusted and the
    median share of M1 with stereo evidence; None without the file."""
    import json

    path = run.priors_dir / "summary.json"
    if not path.is_file():
        return None
    views = (json.loads(path.read_text()).get("views") or {}).values()
    ious = [float(v["m0_m1_iou"]) for v in views if v.get("m0_m1_iou") is not None]
    if not ious:
        return None
    evidence = [float(v["m0_evidence"]) for v in views if v.get("m0_evidence") is not None]
    return {
        "mask_iou_median": float(np.median(ious)),
        "mask_iou_min": float(np.min(ious)),
        "mask_untrusted": float(np.mean([v.get("m0_trusted") is False for v in views])),
        "mask_evidence_median": float(np.median(evidence)) if evidence else float("nan"),
    }


def trust_facts(
    run: RunFolder, T: np.ndarray, start: np.ndarray, terms: Mapping[str, float], max_points: int = 3000
) -> dict[str, float]:
    """What says whether a refinement's result can be trusted below a pixel (``subpixel_checks`` judges):
    the clutter in front of the BIM at ``T`` (``occluded``), the masks' agreement with the BIM, and how far
    the refinement moved its ``start`` in the photos (``refine_shift_px``, on the building cloud)."""
    facts: dict[str, float] = {"occluded": float(terms.get("occluded", float("nan")))}
    facts.update(read_mask_agreement(run) or {})
    if run.building_ply.is_file() and run.sfm_dir.is_dir():
        import open3d as o3d

        from bim_align.io.colmap import read_sparse_model

        A = np.asarray(o3d.io.read_point_cloud(str(run.building_ply)).points, np.float64)
        if len(A) > max_points:
            A = A[np.random.default_rng(0).choice(len(A), max_points, replace=False)]
        cams = list(read_sparse_model(run.sfm_dir).cameras.values())
        if len(A) >= 10 and cams:
            facts["refine_shift_px"] = pose_shift_px(start, T, A, cams)
            facts["refine_shift"] = facts["refine_shift_px"] / mean_diagonal_px(cams)
    s_start = float(np.cbrt(np.linalg.det(np.asarray(start, np.float64)[:3, :3])))
    facts["refine_scale_change"] = float(
        np.cbrt(np.linalg.det(np.asarray(T, np.float64)[:3, :3])) / s_start - 1.0
    )
    return facts


EDGE_MOVED_TOO_FAR = "rejected (moved too far)"
EDGE_VERIFIED_WORSE = "rejected (verified worse than its start)"
EDGE_DISAGREES = (EDGE_MOVED_TOO_FAR, EDGE_VERIFIED_WORSE)
"""The edge polish's outcomes (``refine._edge_polish`` writes them) that say the mask-free edges disagree
with the result; a polish that merely did not lower its own cost found the result at an edge minimum,
which is no doubt."""


def refine_shift_unsettled(facts: Mapping[str, float], cfg: VerifyConfig) -> bool:
    """The fine stage moved its start further than ``cfg.max_refine_shift`` and the edge polish's split check
    (where it ran) does not settle it: the mask-free edges do not pin the pose consistently either."""
    shift = facts.get("refine_shift", float("nan"))
    split = facts.get("edge_split", float("nan"))
    refereed = bool(np.isfinite(split))
    return bool(
        np.isfinite(shift) and shift > cfg.max_refine_shift and (not refereed or split > cfg.max_edge_split)
    )


def shift_views(verifier: Verifier, T_photo: np.ndarray, start: np.ndarray) -> dict[str, float]:
    """The facts ``subpixel_checks`` reads to referee a refine shift by the verification: the per-view
    comparison (``verify.view_consistency``) of the photometric result ``T_photo`` over its ``start``."""
    c = verifier.consistency(T_photo, start)
    t = c.get("t")
    if t is None:  # under two views: no comparison to make
        return {}
    return {
        "refine_shift_t": float(t),
        "refine_shift_wins": float(c["wins"]),
        "refine_shift_views": float(c["views"]),
    }


def subpixel_checks(facts: Mapping[str, float], cfg: VerifyConfig) -> tuple[list[str], list[str]]:
    """(names, reasons) of the checks on ``trust_facts`` that say the final result is not trustworthy at
    the sub-pixel level, although it may explain the photos at the verification's coarse resolution."""
    names: list[str] = []
    reasons: list[str] = []
    occ = facts.get("occluded", float("nan"))
    if np.isfinite(occ) and occ > cfg.max_occluded:
        names.append("occluded")
        reasons.append(
            f"{100 * occ:.0f}% of the BIM's observed pixels lie behind something in front of it "
            f"(scaffold, crane, containers; at most {100 * cfg.max_occluded:.0f}% expected): the masks "
            "and depth the fine stage fits hold clutter, so its sub-pixel result is likely biased"
        )
    iou = facts.get("mask_iou_median", float("nan"))
    if np.isfinite(iou) and iou < cfg.min_mask_iou:
        names.append("mask_iou")
        reasons.append(
            f"the building masks agree with the aligned BIM's silhouette only at median IoU {iou:.2f} "
            f"(at least {cfg.min_mask_iou:g} expected): check the masks under priors/masks"
        )
    if refine_shift_unsettled(facts, cfg) and not views_agree(
        facts.get("refine_shift_t"), cfg.refine_shift_t
    ):
        names.append("refine_shift")
        px = facts.get("refine_shift_px", float("nan"))
        shift = facts["refine_shift"]
        refereed = bool(np.isfinite(facts.get("edge_split", float("nan"))))
        t = facts.get("refine_shift_t", float("nan"))
        reasons.append(
            f"the fine stage moved the geometrically polished coarse result by {px:.2f} px "
            f"({1000 * shift:.2f} per mille of the photos' diagonal; at most {1000 * cfg.max_refine_shift:.2f} "
            "expected): the photos and the building cloud's geometry disagree below a pixel, so nothing "
            "vouches for a sub-pixel result; check the overlays"
            + (
                f"; the BIM's edges fitted to the even and to the odd photos disagree by "
                f"{facts.get('edge_split_px', float('nan')):.2f} px (at most {1000 * cfg.max_edge_split:.2f} "
                "per mille of the diagonal expected), so they do not settle it"
                if refereed
                else ""
            )
            + (
                f"; the verification prefers the moved result in {int(facts['refine_shift_wins'])} of "
                f"{int(facts['refine_shift_views'])} views, t {t:.1f} (at least {cfg.refine_shift_t:g} "
                "would settle it)"
                if np.isfinite(t) and cfg.refine_shift_t is not None
                else ""
            )
        )
    if facts.get("edge_disagrees"):
        names.append("edge_disagrees")
        reasons.append(
            f"the BIM's visible edges, fitted to the photos without any mask, pull the result "
            f"{facts.get('edge_shift_px', float('nan')):.2f} px away, further than the fine stage's result "
            "could follow (the edge polish was rejected: it moved beyond its limits or verified clearly "
            "worse): the mask-free and the masked evidence disagree, so nothing vouches for a sub-pixel "
            "result; check the overlays"
        )
    ds = facts.get("refine_scale_change", float("nan"))
    if np.isfinite(ds) and abs(ds) > cfg.max_refine_scale_change:
        names.append("refine_scale")
        reasons.append(
            f"the fine stage changed the scale of the geometrically polished coarse result by "
            f"{100 * ds:+.2f}% (at most {100 * cfg.max_refine_scale_change:.2g}% expected): the photometric "
            "and the geometric evidence disagree on the building's size, the sign of a biased fit "
            "(clutter in the masks, BIM faces no camera sees)"
        )
    return names, reasons


def up_cosine(T: np.ndarray, init_search: Mapping[str, Any]) -> float | None:
    """Cosine between the BIM's up mapped by ``T`` and the as-built up, when both are known (the BIM's
    declared or settled by its geometry, as the init stage recorded them), else None."""
    bim_up = init_search.get("bim_up") or {}
    sfm_up = (init_search.get("asbuilt_up") or {}).get("up")
    if not bim_up.get("sign_settled") or not bim_up.get("hypotheses") or sfm_up is None:
        return None
    from bim_align.align import sim3

    u = sim3.apply_rotation(np.asarray(T, np.float64), np.asarray(bim_up["hypotheses"][0], np.float64)[None])[
        0
    ]
    return float(u @ np.asarray(sfm_up, np.float64))


def stage_verifier(
    run: RunFolder, cameras: Mapping[str, Camera], V: np.ndarray, F: np.ndarray, alignment: AlignmentArtifact
) -> Verifier | None:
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
    icfg = (
        InitConfig.model_validate(search["init_config"])
        if isinstance(search.get("init_config"), dict)
        else InitConfig()
    )
    return make_verifier(run, cameras, V, F, A, search.get("ground_plane"), icfg, int(search.get("seed", 0)))


CHAINED_STAGES = ("init", "coarse", "fine")
"""The stages each of which starts from the one before (the ICP row is a peer, not in the chain)."""


def edges_prefer_rival(tie: Mapping[str, Any] | None) -> bool:
    """Whether the initial stage's edge tie-break (its ``init_search.edge_tie_break`` record; None: it did not run)
    fitted some tied candidate's edges better (a lower cost) than the chosen one's, by however little."""
    if not tie:
        return False
    costs = {
        c["candidate"]: float(c["cost"])
        for c in tie.get("candidates") or []
        if c.get("finite", True) and c.get("cost") is not None
    }
    chosen = tie.get("chosen")
    others = [v for k, v in costs.items() if k != chosen]
    return bool(chosen in costs and others and min(others) < costs[chosen])


FAIR_MARGINS = ("init", "multi-start")
"""Margins measured between poses refined alike (the initial candidates; a multi-start's refined starts)."""


def _chained_margin(
    margin: float | None,
    views: Mapping[str, float | None] | None,
    alignment: AlignmentArtifact,
    verification: Mapping[str, Any],
) -> tuple[float | None, Mapping[str, float | None] | None, str]:
    """A refinement stage's margin, with the per-view consistency of the same comparison and where it came
    from (``"own"``, ``"multi-start"``, ``"init"``): the smallest of its own margin, a multi-start's fresh one
    and the fair margins of the stages before it.

    Its own margin (``margin``, ``views``) compares its *refined* pose with *unrefined* rivals, so it grows by
    refinement alone: it cannot exceed the ambiguity measured between poses refined alike, the initial
    stage's margin or a multi-start's (``multi_start_margin``, ``FAIR_MARGINS``). An earlier refinement's own
    margin is no such measure (its pose is not this stage's), so it is not inherited: a coarse result that
    verified a little worse than its start does not make the fine result that verifies better ambiguous.
    """
    options: list[tuple[float, Mapping[str, float | None] | None, str]] = []
    if margin is not None:
        options.append((float(margin), views, "own"))
    fresh = verification.get("multi_start_margin")
    if fresh is not None:
        options.append((float(fresh), verification.get("multi_start_views"), "multi-start"))
    for k, c in (alignment.summary.get("stages_confidence") or {}).items():
        if k not in CHAINED_STAGES or not isinstance(c, Mapping) or c.get("margin") is None:
            continue
        source = c.get("margin_source", "init" if k == "init" else "multi-start")  # older records: inherited
        if source in FAIR_MARGINS:
            options.append((float(c["margin"]), c.get("margin_views"), source))
    if not options:
        return None, None, "own"
    return min(options, key=lambda o: o[0])


def up_disagreement(search: Mapping[str, Any]) -> list[str]:
    """The reason, if any, that the as-built up directions (ground plane, cameras) disagree: a fact of the
    initial stage that no refinement changes, so every stage reports it."""
    up = search.get("asbuilt_up") or {}
    if up.get("agree") is False and up.get("angle_deg") is not None:
        return [f"the ground plane and the cameras disagree on up by {float(up['angle_deg']):.0f} deg"]
    return []


def _stage_of(alignment: AlignmentArtifact) -> str | None:
    """The chained stage that follows the last one ``alignment`` holds (the stage now being assessed)."""
    done = [k for k in CHAINED_STAGES if k in (alignment.stages or {})]
    if not done:
        return None
    i = CHAINED_STAGES.index(done[-1])
    return CHAINED_STAGES[i + 1] if i + 1 < len(CHAINED_STAGES) else None


def _final_stage_facts(
    run: RunFolder,
    T: np.ndarray,
    alignment: AlignmentArtifact,
    terms: Mapping[str, float],
    verification: Mapping,
    vcfg: VerifyConfig,
    verifier: Verifier | None = None,
) -> dict[str, float]:
    """``trust_facts`` of the final stage's result ``T``, with what its edge polish (if any) recorded and, where
    the refine shift is otherwise unsettled and a ``verifier`` is given, the verification's view-by-view
    comparison of the moved result with its start (``shift_views``)."""
    edge = verification.get("edge_polish") or {}
    T_photo = photometric_result(T, verification)
    start = np.asarray(alignment.bim_to_sfm, np.float64)
    facts = trust_facts(run, T_photo, start, terms)
    if edge.get("shift_px") is not None:
        # the shift is report-only: on the tuning runs it did not separate good from biased results
        facts["edge_shift_px"] = float(edge["shift_px"])
        facts["edge_inlier_rms_px"] = float(edge.get("inlier_rms_px") or float("nan"))
    outcome = str(edge.get("outcome") or "")
    if outcome.startswith(EDGE_DISAGREES):
        # the mask-free edges pulled the pose somewhere the result could not follow
        facts["edge_disagrees"] = 1.0
    if edge.get("split") is not None and edge.get("outcome") == "applied":
        facts["edge_split_px"] = float(edge["split_px"])
        facts["edge_split"] = float(edge["split"])
    if verifier is not None and vcfg.refine_shift_t is not None and refine_shift_unsettled(facts, vcfg):
        facts.update(shift_views(verifier, T_photo, start))
    return facts


def photometric_result(T: np.ndarray, verification: Mapping[str, Any]) -> np.ndarray:
    """The final stage's photometric (3DGS) result that the refine-shift checks compare with its geometric start,
    as calibrated: an applied edge polish moved it on (by 0.4-0.7 px on the tuning runs, good and bad alike),
    so they read the polish's start; else ``T`` itself."""
    edge = verification.get("edge_polish") or {}
    if edge.get("outcome") == "applied" and edge.get("start_matrix") is not None:
        return np.asarray(edge["start_matrix"], np.float64)
    return np.asarray(T, np.float64)


def stage_confidence(
    terms: dict | None,
    T: np.ndarray,
    alignment: AlignmentArtifact,
    loss: float,
    verification: dict,
    stage: str | None = None,
    verifier: Verifier | None = None,
) -> dict[str, Any]:
    """Confidence of a stage after the initial one: its verification ``terms`` at its pose ``T``, its margin
    over the best distinct initial candidate, the up check; ``loss`` (the photometric loss, when the stage
    has one) and what the stage did with its result (``verification``) are recorded with it. The final
    refinement (``stage`` ``FINAL_STAGE``; None: the chained stage after the last one ``alignment`` holds)
    also gets the sub-pixel trust checks (``subpixel_checks``), recorded under ``subpixel``. With the stage's
    ``verifier`` its own margin gets its per-view consistency (``verify.view_consistency``)."""
    from bim_align.align.config import InitConfig
    from bim_align.align.initial import distinct
    from bim_align.run_folder import RunFolder

    if terms is None:
        return {
            "level": "low",
            "score": None,
            "margin": None,
            "terms": {},
            "fired": ["not_verified"],
            "reasons": ["not verified: no building cloud or cameras to check the pose against"],
        }
    search = alignment.init_search or {}
    vcfg = (
        InitConfig.model_validate(search["init_config"]).verify
        if isinstance(search.get("init_config"), dict)
        else VerifyConfig()
    )
    notes, fired = up_disagreement(search), []
    fired += ["up_disagreement"] * len(notes)
    subpixel = None
    if (stage or _stage_of(alignment)) == FINAL_STAGE and alignment.run_dir:
        facts = _final_stage_facts(
            RunFolder(alignment.run_dir), T, alignment, terms, verification, vcfg, verifier
        )
        names, reasons = subpixel_checks(facts, vcfg)
        subpixel = {"facts": facts, "fired": names}
        notes, fired = notes + reasons, fired + names
    evidence = search.get("evidence") or {}
    if "centre" not in evidence:
        conf = assess(terms, vcfg, None, up_cosine(T, search), notes, fired)
    else:
        centre, scale = np.asarray(evidence["centre"], np.float64), float(evidence["scale"])
        others = [
            c
            for c in alignment.init_candidates
            if getattr(c, "matrix", None) is not None
            and getattr(c, "rival", True)
            and distinct(np.asarray(c.matrix, np.float64), T, centre, scale, vcfg)
        ]
        margin, views = None, None
        if others:
            rival = max(others, key=lambda c: c.score)
            margin = float(terms["score"] - rival.score)
            if verifier is not None and margin < vcfg.min_margin:
                views = verifier.consistency(T, np.asarray(rival.matrix, np.float64))
        margin, views, source = _chained_margin(margin, views, alignment, verification)
        conf = assess(
            terms,
            vcfg,
            margin,
            up_cosine(T, search),
            notes,
            fired,
            views,
            edges_prefer_rival(search.get("edge_tie_break")),
        )
        conf["margin_source"] = source
    if subpixel is not None:
        conf["subpixel"] = subpixel
    if (
        verification.get("rejected_matrix") is not None
    ):  # a fact to report; the start's own checks decide the level
        conf["reasons"].append(
            "this stage's own result explained the photos worse than its start and was discarded"
        )
    conf["photometric_loss"] = float(loss) if np.isfinite(loss) else None
    return conf
