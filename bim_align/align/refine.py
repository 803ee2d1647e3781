"""The coarse and fine 3DGS alignment stages (paper 2.4-2.5): stage functions over the run folder.

Each stage samples fresh Gaussians on the BIM placed by the previous stage's matrix (B_init for
coarse, B_coarse for fine), learns one Sim(3) on top of it, and writes the composed BIM->SfM
matrix into ``alignment.json`` under its own name. A failed stage raises before anything is
written, so the previous stage's alignment is never lost.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bim_align.align.alignment_file import write_alignment
from bim_align.align.confidence import (
    EDGE_MOVED_TOO_FAR,
    EDGE_VERIFIED_WORSE,
    stage_confidence,
    stage_verifier,
)
from bim_align.align.config import IcpConfig, TrainConfig
from bim_align.align.gaussians import gaussians_from_mesh, transform_points
from bim_align.align.losses import stage_loss_config
from bim_align.align.sim3_torch import decompose_similarity
from bim_align.align.trainer import (
    MeshSilhouette,
    ProgressFn,
    RenderFn,
    TrainResult,
    train_phase,
)
from bim_align.align.verify import Verifier
from bim_align.align.views import (  # noqa: F401 - views_from_synthetic re-exported
    TrainView,
    ViewBank,
    load_views,
    read_cover_points,
    views_from_synthetic,
)
from bim_align.artifacts import (
    AlignmentArtifact,
    BimArtifact,
    PriorsArtifact,
    ReconstructionArtifact,
    SurveyArtifact,
)
from bim_align.cameras import mean_diagonal_px
from bim_align.errors import InputError
from bim_align.priors.segmentation import outline_from_building_cloud
from bim_align.run_folder import RunFolder


@dataclass
class StageOutcome:
    """A refinement's result before it is written anywhere."""

    matrix: np.ndarray
    """The composed 4x4 BIM->SfM similarity after the stage."""
    result: TrainResult
    notes: list[str] = field(default_factory=list)


# --- inputs -----------------------------------------------------------------------------------------


def load_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"BIM mesh {p} does not exist; run the BIM stage first")
    mesh = trimesh.load(str(p), force="mesh", process=False)
    if len(mesh.faces) == 0:
        raise InputError(f"BIM mesh {p} has no triangles; re-export the BIM as a triangle mesh")
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def stage_mesh(bim: BimArtifact) -> tuple[np.ndarray, np.ndarray]:
    """The BIM stage's float64 mesh (``bim/mesh.npz``; ``bim.ply`` is float32, millimetres apart at
    georeferenced coordinates), as the initial alignment, ICP and the metrics read it."""
    from bim_align.io.bim import read_bim

    if "npz" not in bim.files or not bim.path("npz").is_file():
        raise InputError(
            f"the BIM artifact names no mesh.npz (files: {sorted(bim.files)}); re-run the BIM stage"
        )
    mesh = read_bim(bim)
    if len(mesh.faces) == 0:
        raise InputError(f"BIM mesh {bim.path('npz')} has no triangles; re-export the BIM as a triangle mesh")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)


# --- the stage core (no run folder: tests and benchmarks call it with ground-truth cameras) ----------


def refine_alignment(
    vertices: np.ndarray,
    faces: np.ndarray,
    previous: np.ndarray,
    views: list[TrainView],
    cfg: TrainConfig,
    device: str = "cpu",
    backend: str = "auto",
    progress: ProgressFn | None = None,
    render_fn: RenderFn | None = None,
) -> StageOutcome:
    """One refinement stage: Gaussians on the BIM placed by ``previous`` (4x4 BIM->SfM), one Sim(3).

    Returns the composed matrix delta @ previous. Raises DivergenceError when every restart diverged.
    """
    previous = np.asarray(previous, dtype=np.float64)
    if previous.shape != (4, 4) or not np.isfinite(previous).all():
        raise InputError(
            "the previous alignment matrix must be a finite 4x4 similarity; re-run the initial alignment"
        )
    notes: list[str] = []
    if device == "auto":
        import torch

        device = "cuda" if torch.cuda.is_available() else "cpu"
    if cfg.mask != "none" and not all(v.has_mask for v in views):
        notes.append(f"mask {cfg.mask} missing for some views: those views are unmasked")
    bank = ViewBank(views, device=device)

    def build(seed: int):
        return gaussians_from_mesh(
            vertices,
            faces,
            previous,
            cfg.n_points,
            seed=seed,
            sh_degree=cfg.sh_degree,
            sigma_factor=cfg.sigma_factor,
            flatness=cfg.flatness,
            opacity=cfg.opacity_init,
        )

    silhouette = None
    cfg, loss_notes = stage_loss_config(cfg, target_masks=bank.has_mask)
    notes += loss_notes
    if cfg.lambda_silhouette > 0 or cfg.silhouette_band > 0:
        silhouette = MeshSilhouette(transform_points(previous, vertices), faces)
    res = train_phase(
        build,
        bank,
        cfg,
        device=device,
        backend=backend,
        progress=progress,
        silhouette=silhouette,
        render_fn=render_fn,
    )
    return StageOutcome(res.delta @ previous, res, notes + res.notes)


# --- stage functions (the contract) -------------------------------------------------------------------


def _mask_dir(priors: PriorsArtifact | None, cfg: TrainConfig, run: RunFolder) -> tuple[Path | None, str]:
    if cfg.mask == "none":
        return None, "none (configured)"
    if priors is None:
        return None, f"none: no priors artifact, {cfg.mask} unavailable"
    rel = priors.mask_dirs.get(cfg.mask)
    if not rel:
        return None, f"none: priors have no {cfg.mask} masks (have {sorted(priors.mask_dirs)})"
    p = Path(rel) if Path(rel).is_absolute() else run.root / rel
    if not p.is_dir():
        return None, f"none: mask folder {p} missing"
    return p, cfg.mask


@dataclass
class _StageInputs:
    """What a stage trains and verifies with, read from the run folder."""

    cfg: TrainConfig
    """The stage's config after the run-time loss changes (``stage_loss_config``) and the mask found."""
    views: list[TrainView]
    vertices: np.ndarray
    faces: np.ndarray
    verifier: Verifier | None
    mask_used: str
    has_depth: bool
    notes: list[str]
    ground_samples: np.ndarray | None = None
    """Surface samples of the whole BIM (its frame) for the below-ground check (``sank_below_ground``)."""


def _stage_inputs(
    survey: SurveyArtifact,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact | None,
    cfg: TrainConfig,
    run: RunFolder,
) -> _StageInputs:
    from bim_align.io.colmap import read_sparse_model

    model = read_sparse_model(run.sfm_dir)
    mask_dir, mask_used = _mask_dir(priors, cfg, run)
    cfg, notes = stage_loss_config(
        cfg,
        target_masks=mask_dir is not None,
        geometric_masks=priors is not None and outline_from_building_cloud(priors.segmenter),
    )
    depth_dir = None
    if priors is not None and priors.depth_dir:
        dd = Path(priors.depth_dir)
        depth_dir = dd if dd.is_absolute() else run.root / dd
        if not depth_dir.is_dir():
            depth_dir = None
    survey_names = {im.name for im in survey.images} if survey.images else None
    names = [n for n in model.cameras if survey_names is None or n in survey_names]
    views, view_notes = load_views(
        model.cameras,
        survey.image_dir,
        mask_dir,
        depth_dir,
        names,
        max_long_side=cfg.max_long_side,
        max_views=cfg.max_views,
        cover_points=read_cover_points(run.building_ply),
    )
    if mask_dir is None:
        cfg = cfg.model_copy(update={"mask": "none"})
    V, F = stage_mesh(bim)
    F_train = F
    if cfg.leave_out_not_built:
        F_train, note = _built_faces(run, bim, F, np.asarray(alignment.bim_to_sfm, np.float64))
        notes.append(note)
    from bim_align.align.sampling import sample_surface

    verifier = stage_verifier(run, model.cameras, V, F, alignment)
    ground = None
    if verifier is not None and verifier.evidence.ground is not None:
        ground = sample_surface(V, F, GROUND_SAMPLES, seed=0)[0]
    return _StageInputs(
        cfg, views, V, F_train, verifier, mask_used, depth_dir is not None, notes + view_notes, ground
    )


def _built_faces(run: RunFolder, bim: BimArtifact, F: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, str]:
    """The faces of ``F`` without the BIM elements the as-built evidence reads not built under ``T``, and a note."""
    from bim_align.progress.stage import not_built_faces

    drop, rec = not_built_faces(run, bim, T)
    note = (
        f"left out {rec['not_built_elements']} of {rec['elements']} BIM elements read not built at the start "
        f"pose ({rec['area_fraction']:.1%} of the BIM's area)"
        + (f"; kept all: {rec['kept_all']}" if "kept_all" in rec else "")
    )
    return F[~drop], note


GROUND_SAMPLES = 4000
"""BIM surface samples of the below-ground check: its share is read to 1/4000."""


def sank_below_ground(x: _StageInputs, T: np.ndarray, T0: np.ndarray) -> dict[str, float] | None:
    """The shares of the BIM below the as-built ground under the result ``T`` and its start ``T0``, when ``T``
    puts more of it there than ``T0`` by over ``verify.underground_margin``; else None.

    Repeating storeys explain the photos as well a storey or two lower, the unbuilt upper floors then hidden
    underground where no camera can contradict them; the depth verification cannot see that (it scores the
    sunk pose higher: no more BIM in free space). The initial stage grounds its candidates and breaks such
    ties by the ground (``initial._ground_tie_break``); a refinement that sinks its start is held to the same
    rule: buildings rise from the ground. A basement below the ground is no such change: it is there at the
    start already.
    """
    from bim_align.align.initial import below_ground

    if x.ground_samples is None or x.verifier is None:
        return None
    ev, margin = x.verifier.evidence, x.verifier.cfg.underground_margin
    after, before = below_ground(x.ground_samples, T, ev), below_ground(x.ground_samples, T0, ev)
    return {"result": after, "start": before} if after - before > margin else None


@dataclass
class _Runner:
    """Where and how a stage's refinements run: the run folder (the polish's building cloud), the device and
    renderer backend, the progress sink and the run's ICP settings for the polish."""

    run: RunFolder
    device: str
    backend: str
    progress: ProgressFn | None
    icp_cfg: IcpConfig | None


def _refine_starts(
    starts: list[tuple[str, np.ndarray]], x: _StageInputs, start_terms: dict[str, Any] | None, how: _Runner
) -> list[dict[str, Any]]:
    """Each start refined (and polished), verified, and handed on when its result verifies worse than it or
    sinks the BIM into the ground (``sank_below_ground``)."""
    cfg, verifier = x.cfg, x.verifier
    tries = []
    for label, T0 in starts:
        out = refine_alignment(
            x.vertices,
            x.faces,
            T0,
            x.views,
            cfg,
            device=how.device,
            backend=how.backend,
            progress=how.progress,
        )
        T_3dgs, polish = out.matrix, None
        T_try = T_3dgs
        if cfg.icp_polish:
            T_try, polish = _icp_polish(T_3dgs, x.vertices, x.faces, how.run, cfg, icp_cfg=how.icp_cfg)
        edge = None
        if cfg.edge_polish:
            T_edge_start = T_try
            T_try, edge = _edge_polish(T_try, x, cfg)
            edge["start_matrix"] = T_edge_start.tolist()
        terms = verifier(T_try) if verifier is not None else None
        handed_on, eff = False, (terms["score"] if terms is not None else 0.0)
        t0_terms, why, sank = None, None, None
        if terms is not None and cfg.keep_if_not_worse:
            # each start, like the stage, counts as its start when its result explains the photos worse,
            # or sank the building into the ground
            t0_terms = start_terms if label == "start" else verifier(T0)
            sank = sank_below_ground(x, T_try, T0)
            reasons = []
            if terms["score"] < t0_terms["score"] - cfg.keep_tolerance:
                reasons.append("verified worse than that start")
            if sank is not None:
                reasons.append(
                    f"put {sank['result']:.0%} of the BIM below the as-built ground "
                    f"(its start {sank['start']:.0%})"
                )
            why = " and ".join(reasons) or None
            if why is not None:
                handed_on, eff = True, t0_terms["score"]
                if label != "start":  # the stage's own start: its outcome says so (``_verify_stage``)
                    x.notes.append(f"the result from {label} {why} and was discarded")
        tries.append(
            {
                "label": label,
                "start": T0,
                "out": out,
                "T_3dgs": T_3dgs,
                "T": T_try,
                "polish": polish,
                "edge_polish": edge,
                "terms": terms,
                "handed_on": handed_on,
                "why_handed_on": why,
                "sank": sank,
                "effective_score": eff,
            }
        )
    return tries


def _verify_stage(
    stage: str,
    tries: list[dict[str, Any]],
    best: dict[str, Any],
    T_start: np.ndarray,
    start_terms: dict[str, Any] | None,
    cfg: TrainConfig,
    notes: list[str],
) -> tuple[np.ndarray, dict[str, Any]]:
    """The stage's matrix (its result, or its start when the result verified worse) and its verification record."""
    if start_terms is None:
        return best["T"], {"outcome": "not verified (no building cloud or cameras)"}
    T = best["T"]
    verification: dict[str, Any] = {
        "start_score": start_terms["score"],
        "result_score": best["terms"]["score"],
        "start_terms": start_terms,
        "result_terms": best["terms"],
        "tries": [
            {
                "from": r["label"],
                "score": r["terms"]["score"],
                "handed_on_its_start": r["handed_on"],
                **({"why": r["why_handed_on"]} if r["why_handed_on"] else {}),
                **({"retry": r["retry"]} if "retry" in r else {}),
            }
            for r in tries
        ],
    }
    others = [r for r in tries if r["label"] != best["label"]]
    if others:
        # the ambiguity measured afresh: every start refined, the kept one against the best other
        verification["multi_start_margin"] = best["effective_score"] - max(
            r["effective_score"] for r in others
        )
        notes.append(
            f"multi-start from {len(others) + 1} initial candidates (init margin small); kept the one "
            f"from {best['label']} (score {best['terms']['score']:.3f})"
        )
    worse_than_stage_start = best["terms"]["score"] < start_terms["score"] - cfg.keep_tolerance
    if best["handed_on"] or (cfg.keep_if_not_worse and worse_than_stage_start):
        # a handed-on try is the best only when it is the stage's own start's (``_best_try``)
        T = T_start
        if best["sank"] is None:
            why = (
                f"the result verified worse ({best['terms']['score']:.3f} < "
                f"{start_terms['score']:.3f} - {cfg.keep_tolerance:g})"
            )
        else:
            why = f"the result {best['why_handed_on']}"
        verification["outcome"] = f"handed on its start: {why}"
        verification["rejected_matrix"] = best["T"].tolist()
        notes.append(f"{stage} {verification['outcome']}")
    else:
        verification["outcome"] = "kept its result"
    return T, verification


def _stage_summary(x: _StageInputs, out: StageOutcome, verification: dict[str, Any]) -> dict[str, Any]:
    r, cfg = out.result, x.cfg
    s, _, _ = decompose_similarity(r.delta)
    ang = math.degrees(math.acos(np.clip((np.trace(r.delta[:3, :3] / s) - 1) / 2, -1, 1)))
    return {
        "steps": r.steps,
        "time_per_step_s": round(r.time_per_step_s, 4),
        "stopped_early": r.stopped_early,
        "restarts": r.restarts,
        "mask": x.mask_used,
        "depth": "yes" if x.has_depth and cfg.lambda_depth > 0 else "no",
        "views": len(x.views),
        "n_gaussians": cfg.n_points,
        "views_per_step": cfg.views_per_step,
        "lambda_silhouette": cfg.lambda_silhouette,
        "delta_scale": s,
        "delta_angle_deg": ang,
        "delta_translation": float(np.linalg.norm(r.delta[:3, 3])),
        "final_loss": r.final_loss,
        "verification": verification["outcome"],
        "notes": x.notes,
    }


def _run_stage(
    stage: str,
    survey: SurveyArtifact,
    recon: ReconstructionArtifact | None,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact | None,
    cfg: TrainConfig,
    run: RunFolder,
    device: str,
    backend: str,
    progress: ProgressFn | None,
    icp_cfg: IcpConfig | None = None,
) -> AlignmentArtifact:
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    t0 = time.perf_counter()
    # Stage records in run.json belong to the orchestrator (the flow, a benchmark), which names and
    # times each stage once; this stage's facts go into the artifact's summary.
    x = _stage_inputs(survey, bim, alignment, priors, cfg, run)
    cfg, verifier = x.cfg, x.verifier
    T_start = np.asarray(alignment.bim_to_sfm, dtype=np.float64)
    start_terms = verifier(T_start) if verifier is not None else None
    starts = [("start", T_start)] + (_multi_starts(alignment, cfg, verifier) if stage == "coarse" else [])
    how = _Runner(run, device, backend, progress, icp_cfg)
    tries = _refine_starts(starts, x, start_terms, how)
    best = _best_try(tries, verifier)
    if _retry_wanted(best, cfg):
        best = _retry_without_not_built(best, tries, x, bim, start_terms, how)
    out, polish = best["out"], best["polish"]
    x.notes += out.notes
    if polish is not None:
        x.notes.append(f"ICP polish: {polish['outcome']}")
    if best["edge_polish"] is not None:
        x.notes.append(f"edge polish: {best['edge_polish']['outcome']}")
    T, verification = _verify_stage(stage, tries, best, T_start, start_terms, cfg, x.notes)
    if verifier is not None and "multi_start_margin" in verification:
        # the fresh margin's comparison view by view (the confidence's ``min_margin_t``)
        rival = max((r for r in tries if r["label"] != best["label"]), key=lambda r: r["effective_score"])
        verification["multi_start_views"] = verifier.consistency(_effective_T(best), _effective_T(rival))
    if best["edge_polish"] is not None:
        # the sub-pixel checks read what the mask-free edge fit said about the 3DGS result
        ep = best["edge_polish"]
        keys = ("outcome", "shift_px", "inlier_rms_px", "matched_share", "split_px", "split", "start_matrix")
        verification["edge_polish"] = {k: ep.get(k) for k in keys}
    kept_start = T is T_start
    final_terms = None
    if verifier is not None:
        final_terms = start_terms if kept_start else best["terms"]
    art = alignment.model_copy(deep=True)
    art.run_dir = str(run.root)
    if cfg.icp_polish or cfg.edge_polish:
        art.stages[f"{stage}_3dgs"] = (T if kept_start else best["T_3dgs"]).tolist()
    art.stages[stage] = T.tolist()
    art.bim_to_sfm = T.tolist()
    art.scale = float(np.cbrt(np.linalg.det(T[:3, :3])))
    r = out.result
    art.history[stage] = {
        **r.history,
        "steps": r.steps,
        "stopped_early": r.stopped_early,
        "restarts": r.restarts,
        "time_per_step_s": r.time_per_step_s,
        **({"icp_polish": polish} if polish is not None else {}),
        **({"edge_polish": best["edge_polish"]} if best["edge_polish"] is not None else {}),
        "verification": verification,
    }
    stages_conf = dict(alignment.summary.get("stages_confidence") or {})
    stages_conf[stage] = stage_confidence(
        final_terms, T, alignment, r.final_loss, verification, verifier=verifier
    )
    art.summary = {
        **alignment.summary,
        stage: _stage_summary(x, out, verification),
        "stages_confidence": stages_conf,
        "confidence": stages_conf[stage]["level"],
    }
    art.wall_s = time.perf_counter() - t0
    write_alignment(run, art, stage)
    art.add_file("alignment", run.alignment_json)
    return art


def _sank(t: dict[str, Any]) -> bool:
    """The try was handed on because (among others) its result sank the BIM into the ground."""
    return t["sank"] is not None


def _retry_wanted(best: dict[str, Any], cfg: TrainConfig) -> bool:
    """The kept try was handed on (it sank the BIM, or verified worse than its start) and its rule asks for a retry
    without the elements read not built; never when the stage leaves them out already."""
    if not best["handed_on"] or cfg.leave_out_not_built:
        return False
    return cfg.retry_sunk_without_not_built if _sank(best) else cfg.retry_worse_without_not_built


def _retry_without_not_built(
    best: dict[str, Any],
    tries: list[dict[str, Any]],
    x: _StageInputs,
    bim: BimArtifact,
    start_terms: dict[str, Any] | None,
    how: _Runner,
) -> dict[str, Any]:
    """The kept start refined again without the BIM elements read not built there, when its result sank or
    verified worse than it (``_retry_wanted``).

    A result sinks when the unbuilt storeys pull the photometric fit down onto the built ones, and verifies worse
    when they pull it off them in scale or sideways; without them nothing pulls (``leave_out_not_built``, off by
    default because at a pose still off it also leaves out built elements where the dense cloud has holes). The
    retry is held to the same rules as every try; it replaces ``best`` only when it is kept (appended to
    ``tries`` either way).
    """
    import dataclasses

    what = "the result sank into the ground" if _sank(best) else "the result verified worse than its start"
    try:
        F_built, note = _built_faces(how.run, bim, x.faces, best["start"])
    except InputError as e:  # no dense cloud or depth to read the elements from: nothing to leave out
        x.notes.append(f"{what}; no retry: {e}")
        return best
    x.notes.append(f"{what}; refined again from {best['label']}: {note}")
    if len(F_built) == len(x.faces):
        return best
    x2 = dataclasses.replace(x, faces=F_built)
    retry = _refine_starts([(best["label"], best["start"])], x2, start_terms, how)[0]
    retry["retry"] = "without the elements read not built"
    tries.append(retry)
    return best if retry["handed_on"] else retry


def _effective_T(r: dict[str, Any]) -> np.ndarray:
    """The pose a try stands for: its result, or its start where it handed that on (``effective_score``)."""
    return np.asarray(r["start"] if r["handed_on"] else r["T"], np.float64)


def _best_try(tries: list[dict[str, Any]], verifier: Verifier | None) -> dict[str, Any]:
    """The stage's own start's try, unless another start's verifies better by the verification margin.

    A try whose result verified worse than its start (or sank it) counts with its start's score (the stage then
    hands on the start, see ``keep_if_not_worse``); another start's try counts only with a result it kept: an
    initial candidate's own score is no reason to overrule the initial stage's choice, which may rest on
    more than that score (the ground and edge tie-breaks).
    Different starts end in different basins; a score difference below ``verify.min_margin`` is the one the
    confidence calls indistinguishable, so it is no reason to leave the initial alignment's choice.
    """
    if verifier is None:
        return tries[0]
    best = tries[0]
    for r in tries[1:]:
        if r["handed_on"]:
            continue
        if r["effective_score"] > best["effective_score"] + (
            verifier.cfg.min_margin if best is tries[0] else 0.0
        ):
            best = r
    return best


def _multi_starts(
    alignment: AlignmentArtifact, cfg: TrainConfig, verifier: Verifier | None
) -> list[tuple[str, np.ndarray]]:
    """When the initial choice was a near tie, the best distinct runners-up as extra coarse starts."""
    if verifier is None or cfg.multi_start_top <= 1:
        return []
    init = (alignment.summary.get("stages_confidence") or {}).get("init") or {}
    margin = init.get("margin")
    if margin is None or margin >= cfg.multi_start_margin:
        return []
    from bim_align.align.initial import distinct

    chosen = np.asarray(alignment.bim_to_sfm, np.float64)
    picked: list[tuple[str, np.ndarray]] = []
    for c in sorted(alignment.init_candidates, key=lambda c: -c.score):
        M = getattr(c, "matrix", None)
        if M is None or not getattr(c, "rival", True):
            continue
        M = np.asarray(M, np.float64)
        ev = verifier.evidence
        if all(distinct(M, T, ev.centre, ev.scale, verifier.cfg) for T in [chosen] + [p[1] for p in picked]):
            picked.append((f"init candidate {c.rotation_index}", M))
        if len(picked) >= cfg.multi_start_top - 1:
            break
    return picked


def _moved_too_far(d: dict[str, Any], max_deg: float, max_scale: float) -> bool:
    """A polish's change (``sim3_difference``) beyond its limits: it slid somewhere else, its start stands."""
    return bool(d["rotation_deg"] > max_deg or abs(d["scale_ratio"] - 1.0) > max_scale)


def _icp_polish(
    T: np.ndarray,
    V: np.ndarray,
    F: np.ndarray,
    run: RunFolder,
    cfg: TrainConfig,
    *,
    icp_cfg: IcpConfig | None = None,
) -> tuple[np.ndarray, dict[str, Any]]:
    """ICP with scale from the 3DGS result against the building cloud; kept only when it stays near.

    The 3DGS stage captures a start that ICP could not (tens of pixels off); from its result, about
    2 px off, ICP converges to the cloud's own accuracy (0.56-0.68 px on the quick benchmark), which
    the fine stage then refines further. A polish that moves more than ``cfg.icp_polish_max_deg`` or
    ``cfg.icp_polish_max_scale`` is rejected: ICP then slid somewhere else, the 3DGS result stands.
    ``icp_cfg`` is the run's ICP section (iterations, distances, samples); None: ``IcpConfig()`` defaults.
    """
    from bim_align.align.icp import icp_mesh_to_cloud
    from bim_align.align.sim3 import sim3_difference

    if not run.building_ply.is_file():
        return T, {"outcome": f"skipped: no building cloud at {run.building_ply}"}
    import open3d as o3d

    A = np.asarray(o3d.io.read_point_cloud(str(run.building_ply)).points, np.float64)
    if len(A) < 100:
        return T, {"outcome": f"skipped: the building cloud has {len(A)} points"}
    T_icp, info = icp_mesh_to_cloud(V, F, A, T, icp_cfg if icp_cfg is not None else IcpConfig())
    d = sim3_difference(T_icp, T)
    change = {"rotation_deg": float(d["rotation_deg"]), "scale_ratio": float(d["scale_ratio"])}
    if not np.isfinite(T_icp).all() or _moved_too_far(d, cfg.icp_polish_max_deg, cfg.icp_polish_max_scale):
        return T, {"outcome": "rejected (moved too far)", "change": change, "passes": info["passes"]}
    return T_icp, {"outcome": "applied", "change": change, "passes": info["passes"]}


def _edge_polish(T: np.ndarray, x: _StageInputs, cfg: TrainConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """The BIM's visible edges fitted to the photos' gradients from ``T`` (``align/edge_fit.py``), mask-free.

    Kept only when it lowers its own robust cost, stays within ``edge_polish_max_deg`` / ``_max_scale`` and
    verifies no worse than ``T`` (``edge_polish_verify_tolerance``, by default the stage's ``keep_tolerance``): no polish hands on a result that
    explains the photos worse than its start. The record is written to the stage's history either way.
    """
    from bim_align.align.edge_fit import edge_views, fit_edges
    from bim_align.align.sim3 import sim3_difference

    t0 = time.perf_counter()
    views = edge_views(x.views, cfg.edge_fit.blur_sigma_px)
    T_e, rec = fit_edges(x.vertices, x.faces, T, views, cfg.edge_fit)
    d = sim3_difference(T_e, T)
    rec["change"] = {"rotation_deg": float(d["rotation_deg"]), "scale_ratio": float(d["scale_ratio"])}
    outcome = "applied"
    if not np.isfinite(T_e).all() or not rec["cost_result"] < rec["cost_start"]:
        outcome = "rejected (did not lower its robust edge cost)"
    elif _moved_too_far(d, cfg.edge_polish_max_deg, cfg.edge_polish_max_scale):
        outcome = EDGE_MOVED_TOO_FAR
    elif x.verifier is not None:
        before, after = x.verifier(T)["score"], x.verifier(T_e)["score"]
        rec["verify_start"], rec["verify_result"] = float(before), float(after)
        tol = (
            cfg.keep_tolerance
            if cfg.edge_polish_verify_tolerance is None
            else cfg.edge_polish_verify_tolerance
        )
        if after < before - tol:
            outcome = EDGE_VERIFIED_WORSE
    rec["outcome"] = outcome
    if cfg.edge_split_check and outcome == "applied":
        from bim_align.align.edge_fit import split_view_agreement

        rec["split_px"] = split_view_agreement(x.vertices, x.faces, T_e, views, cfg.edge_fit)
        rec["split"] = rec["split_px"] / mean_diagonal_px(v.camera for v in views)
    rec["wall_s"] = time.perf_counter() - t0
    return (T_e if outcome == "applied" else T), rec


def run_coarse(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact | None,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact | None,
    cfg: TrainConfig,
    run: RunFolder,
    device: str = "cpu",
    backend: str = "auto",
    progress: ProgressFn | None = None,
    *,
    icp_cfg: IcpConfig | None = None,
) -> AlignmentArtifact:
    """Coarse stage: Gaussians from B_init, masks cfg.mask (M0), K = cfg.views_per_step.

    ``icp_cfg``: the run's ICP settings for the polish (``cfg.icp_polish``); None: ``IcpConfig()``.
    """
    return _run_stage(
        "coarse", survey, recon, bim, alignment, priors, cfg, run, device, backend, progress, icp_cfg=icp_cfg
    )


def run_fine(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact | None,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    priors: PriorsArtifact | None,
    cfg: TrainConfig,
    run: RunFolder,
    device: str = "cpu",
    backend: str = "auto",
    progress: ProgressFn | None = None,
    *,
    icp_cfg: IcpConfig | None = None,
) -> AlignmentArtifact:
    """Fine stage: Gaussians re-sampled from B_coarse (the alignment's current matrix), masks cfg.mask (M3).

    ``icp_cfg``: the run's ICP settings for the polish (``cfg.icp_polish``); None: ``IcpConfig()``.
    """
    return _run_stage(
        "fine", survey, recon, bim, alignment, priors, cfg, run, device, backend, progress, icp_cfg=icp_cfg
    )
