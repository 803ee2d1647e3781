"""Stage 2 of the priors: M1 from the posed BIM, M2 with instances, M3 with M0 (see ``priors.stage``)."""

from __future__ import annotations

import copy
import json
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from bim_align.artifacts import Artifact, BimArtifact, PriorsArtifact, ReconstructionArtifact, SurveyArtifact
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.geometry import transform_points
from bim_align.hashing import sha256_tree
from bim_align.io.bim import read_bim
from bim_align.io.colmap import read_sparse_model
from bim_align.priors.config import PriorsConfig
from bim_align.priors.inputs import (
    InputIndex,
    dense_seen,
    file_hash,
    input_hash,
    load_image,
    sfm_dir,
    shared,
    working_camera,
)
from bim_align.priors.instances import InstanceSegmenter, SuperpixelInstances
from bim_align.priors.masks import (
    MeshMaskRenderer,
    below_plane,
    depth_in_front_or_missing,
    depth_off_surface,
    evidence_m3,
    free_space_votes,
    iou,
    neighbour_views,
    photo_consistent_masks,
    read_mask,
    refine_with_instances,
    refine_with_labels,
    surface_points,
    trusted_m3,
    write_mask,
)
from bim_align.priors.model_choice import make_instance_segmenter, validate_models
from bim_align.priors.segmentation import auto_m3_source, surface_gate
from bim_align.priors.surface import gate_keeps
from bim_align.run_folder import RunFolder, write_json_atomic


class RefinedMasksBatch(Artifact):
    """What ``refined_masks_batch`` made of one batch of images: its M1/M2/M3 masks (``files``) and the
    per-view numbers ``merge_refined_masks`` puts into ``priors/summary.json``."""

    names: list[str]
    """The images of the batch, in survey order."""
    registered: list[str] = Field(default_factory=list)
    """Those of them SfM registered (the ones with masks)."""
    stage: str = "coarse"
    """The alignment stage the BIM was rendered at."""
    instance_segmenter: str = ""
    """The instance segmenter's name."""
    m3_source: str = "M0"
    """What M3 was cut with (``cfg.m3_source`` resolved)."""
    views: dict[str, dict[str, Any]] = Field(default_factory=dict)
    """Image -> its agreement numbers (``m0_m1_iou``, ...), for the views computed in this batch."""
    computed: int = 0
    """Views whose masks were computed (not found fresh)."""
    instances_kept: int = 0
    """Instances kept by the beta rule, over the computed views."""
    fractions: list[list[float]] = Field(default_factory=list)
    """(M1 fraction, M3 fraction) of each computed view."""


def resolved_m3_source(cfg: PriorsConfig, priors: PriorsArtifact) -> str:
    """``cfg.m3_source`` with ``auto`` resolved from the M0 segmenter."""
    return cfg.m3_source if cfg.m3_source != "auto" else auto_m3_source(priors.segmenter)


def refined_masks_batches(
    names: Sequence[str], cfg: PriorsConfig, priors: PriorsArtifact, batch_size: int
) -> list[list[str]]:
    """How ``refined_masks_batch`` may be mapped over the survey: batches of ``batch_size`` (with M3 cut by
    photo-consistency too: a batch loads its views' neighbours itself)."""
    from bim_align.scaleout import image_batches

    return image_batches(names, batch_size)


class _RefinedInputs:
    """What every image of the refined-masks stage shares: the sparse model, the posed BIM, the keys."""

    def __init__(
        self,
        survey: SurveyArtifact,
        recon: ReconstructionArtifact,
        bim: BimArtifact,
        alignment: Any,
        priors: PriorsArtifact,
        cfg: PriorsConfig,
        run: RunFolder,
        stage: str,
        segmenter: InstanceSegmenter | None,
    ):
        stages = getattr(alignment, "stages", {}) or {}
        if stage not in stages:
            raise InputError(
                f"alignment has no stage '{stage}' (it has {sorted(stages)}): run that stage first"
            )
        T = np.asarray(stages[stage], np.float64)
        sfm = sfm_dir(recon)
        self.sparse = read_sparse_model(sfm)
        # every view at the priors' working size (its M0 was stored at it)
        self.cameras = {n: working_camera(c, cfg.max_long_side) for n, c in self.sparse.cameras.items()}
        mesh = read_bim(bim)  # the float64 BIM, as every other stage reads it
        bim_path = bim.path("npz")
        V, F = mesh.vertices, mesh.faces
        self.renderer = MeshMaskRenderer(transform_points(T, V), F)
        self.inst = segmenter if segmenter is not None else make_instance_segmenter(cfg)
        inst_key = input_hash(
            self.inst.name,
            {k: file_hash(Path(v)) for k, v in validate_models(cfg).items() if k.startswith("instance")},
            cfg.instance_prompts,
            cfg.instance_score_threshold,
        )
        self.m3_source = resolved_m3_source(cfg, priors)
        # "m3": the rule trusted_m3 applies (M1 changed only where M0 has evidence), so older M3s are remade
        base_key = input_hash(
            T.tolist(),
            file_hash(bim_path),
            sha256_tree(sfm),
            inst_key,
            cfg.beta,
            self.m3_source,
            cfg.m3_min_agreement,
            {"m3": 3},
        )
        if self.m3_source == "photo_consistency":  # a view's mask depends on its neighbours' images
            base_key = input_hash(
                base_key,
                sorted((r.name, r.sha256) for r in survey.images),
                cfg.photo_tolerance,
                cfg.photo_blur_px,
                cfg.photo_min_views,
                cfg.photo_neighbours,
            )
        if self.m3_source == "evidence_M0":  # a view's M3 reads its neighbours' depth and the ground
            base_key = input_hash(
                base_key,
                cfg.surface_depth_tolerance,
                cfg.photo_neighbours,
                priors.summary.get("ground_plane"),
            )
        # the gate's not-building call as evidence against M1 (``priors.m3_gate_evidence``)
        self.gate = surface_gate(cfg) if self.m3_source == "evidence_M0" and cfg.m3_gate_evidence else None
        if self.gate is not None:
            base_key = input_hash(
                base_key,
                file_hash(Path(self.gate.model_path)),
                cfg.surface_gate_threshold,
                cfg.m3_gate_depth_tolerance,
            )
        self.gate_threshold = cfg.surface_gate_threshold
        self.base_key = base_key
        self.ground_plane = priors.summary.get("ground_plane")
        self.depth_tolerance = cfg.surface_depth_tolerance
        self.neighbour_k = cfg.photo_neighbours
        # shared by the batches' copies (``for_batch``): computed once, under the lock
        self._near: dict[str, list[str]] = {}
        self._near_lock = threading.Lock()
        self._depths: OrderedDict[str, np.ndarray] = OrderedDict()
        self.m0_dir = Path(priors.run_dir) / priors.mask_dirs.get("M0", "priors/masks/M0")
        self.dirs = {k: run.mask_dir(k) for k in ("M1", "M2", "M3")}
        self.run = run

    def for_batch(self) -> _RefinedInputs:
        """A copy for one batch: everything shared but its own few held depth maps (``dense_depth``)."""
        x = copy.copy(self)
        x._depths = OrderedDict()
        return x

    def neighbours(self, name: str) -> list[str]:
        """The registered views that see most of ``name``'s BIM surface (``masks.neighbour_views``)."""
        with self._near_lock:
            if not self._near:
                order = sorted(self.cameras)
                near = neighbour_views(self.renderer, [self.cameras[n] for n in order], self.neighbour_k)
                self._near.update({n: [order[j] for j in js] for n, js in zip(order, near)})
        return self._near[name]

    def depth_path(self, name: str) -> Path:
        return self.run.dense_dir / "depth" / f"{Path(name).stem}.npy"

    def dense_depth(self, name: str) -> np.ndarray:
        """The dense stage's z-depth of a view on its working grid (0 = none), a few held at a time."""
        if name not in self._depths:
            from bim_align.reconstruct.dense import rescale_depth

            cam = self.cameras[name]
            p = self.depth_path(name)
            z = np.load(p) if p.is_file() else np.zeros((cam.height, cam.width), np.float32)
            self._depths[name] = rescale_depth(z, cam.width, cam.height)
            while len(self._depths) > self.neighbour_k + 2:
                self._depths.popitem(last=False)
        self._depths.move_to_end(name)
        return self._depths[name]

    def in_front_or_unseen(self, name: str, cam: Camera, tolerance: float) -> np.ndarray:
        """[H,W] bool: ``masks.depth_in_front_or_missing`` for this view."""
        hit, bim_z = self.renderer.hits(cam)
        return depth_in_front_or_missing(hit, bim_z, self.dense_depth(name), tolerance)

    def against_bim(self, name: str, cam: Camera, where: np.ndarray) -> np.ndarray:
        """The pixels of ``where`` with positive evidence that the view does not see the BIM's surface there:
        its dense depth off the BIM's, a neighbour's depth beyond the BIM point (seen through), the point
        under the ground. Only ``where`` (the pixels M3 may remove) is tested: the votes cost most."""
        hit, P = surface_points(self.renderer, cam)
        bim_z = self.renderer.hits(cam)[1]
        out = depth_off_surface(hit & where, bim_z, self.dense_depth(name), self.depth_tolerance)
        sel = where[hit]
        Q = P[sel]
        empty, _ = free_space_votes(
            Q, ((self.cameras[j], self.dense_depth(j)) for j in self.neighbours(name)), self.depth_tolerance
        )
        tested = np.zeros(len(P), bool)
        tested[np.flatnonzero(sel)] = (empty > 0) | below_plane(Q, self.ground_plane)
        out[hit] |= tested
        return out


def refined_masks_batch(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    bim: BimArtifact,
    alignment: Any,
    priors: PriorsArtifact,
    cfg: PriorsConfig,
    run: RunFolder,
    names: Sequence[str] | None = None,
    stage: str = "coarse",
    segmenter: InstanceSegmenter | None = None,
) -> RefinedMasksBatch:
    """M1 from the BIM under ``alignment.stages[stage]``, M2 with instance masks (beta), M3 from M2 and M0
    (``masks.trusted_m3``), for the survey images ``names`` (all when None); cached per image."""
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    if segmenter is None:
        stages = getattr(alignment, "stages", {}) or {}
        key = input_hash(
            str(run.root),
            survey.image_dir,
            stage,
            stages.get(stage),
            file_hash(bim.path("npz")),
            sha256_tree(sfm_dir(recon)),
            priors.model_dump(mode="json"),
            cfg.model_dump(mode="json"),
        )
        x = shared(
            "refined-masks",
            key,
            lambda: _RefinedInputs(survey, recon, bim, alignment, priors, cfg, run, stage, None),
        ).for_batch()
    else:  # an object the caller built: its state is in no key
        x = _RefinedInputs(survey, recon, bim, alignment, priors, cfg, run, stage, segmenter)
    wanted = set(names) if names is not None else None
    records = [r for r in survey.images if wanted is None or r.name in wanted]
    if wanted is not None and len(records) != len(wanted):
        raise InputError(
            f"images {', '.join(sorted(wanted - {r.name for r in records})[:5])} are not in the survey "
            f"{survey.image_dir}: batch the survey's own image names"
        )
    registered = [(rec, x.cameras[rec.name]) for rec in records if rec.name in x.cameras]
    for d in x.dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    index = InputIndex(run.priors_dir / "index.json")
    out = RefinedMasksBatch(
        run_dir=str(run.root),
        names=[r.name for r in records],
        registered=[r.name for r, _ in registered],
        stage=stage,
        instance_segmenter=x.inst.name,
        m3_source=x.m3_source,
    )

    def key(rec: Any, cam: Camera) -> str:
        # evidence_M0 reads the view's dense depth and its neighbours' (not the whole folder: batches)
        depths = (
            [file_hash(x.depth_path(n)) for n in (rec.name, *x.neighbours(rec.name))]
            if x.m3_source == "evidence_M0"
            else []
        )
        return input_hash(
            x.base_key, rec.sha256, cam.to_json(), file_hash(x.m0_dir / f"{Path(rec.name).stem}.png"), *depths
        )

    def outputs(rec: Any) -> list[Path]:
        return [x.dirs[k] / f"{Path(rec.name).stem}.png" for k in ("M1", "M2", "M3")]

    stale = [
        (rec, cam)
        for rec, cam in registered
        if not index.fresh(f"masks/{Path(rec.name).stem}", key(rec, cam), *outputs(rec))
    ]
    photo = (
        _photo_masks(x, survey, cfg, [rec.name for rec, _ in stale])
        if x.m3_source == "photo_consistency"
        else {}
    )
    for rec, cam in stale:
        m1, m2, m3, view, kept = _view_masks(x, survey, cfg, run, rec.name, cam, photo.get(rec.name))
        out.views[rec.name] = view
        for p, m in zip(outputs(rec), (m1, m2, m3)):
            write_mask(p, m)
        index.set(f"masks/{Path(rec.name).stem}", key(rec, cam))
        out.computed += 1
        out.instances_kept += kept
        out.fractions.append([float(m1.mean()), float(m3.mean())])
    for rec, _ in registered:
        for k, p in zip(("M1", "M2", "M3"), outputs(rec)):
            out.add_file(f"{k}/{Path(rec.name).stem}", p)
    return out


def _photo_masks(
    x: _RefinedInputs, survey: SurveyArtifact, cfg: PriorsConfig, names: Sequence[str]
) -> dict[str, np.ndarray]:
    """The photo-consistent masks of the views ``names``, each compared with its neighbours among all the
    registered views (photos decoded on demand at the working size, a few held at a time)."""
    if not names:
        return {}
    order = [r.name for r in survey.images if r.name in x.cameras]
    cams = [x.cameras[n] for n in order]
    at = {n: i for i, n in enumerate(order)}
    masks = photo_consistent_masks(
        x.renderer,
        cams,
        lambda i: load_image(survey, order[i], cams[i]),
        cfg.photo_tolerance,
        cfg.photo_blur_px,
        cfg.photo_min_views,
        neighbours=cfg.photo_neighbours,
        views=[at[n] for n in names],
    )
    return dict(zip(names, masks))


def _view_masks(
    x: _RefinedInputs,
    survey: SurveyArtifact,
    cfg: PriorsConfig,
    run: RunFolder,
    name: str,
    cam: Camera,
    photo: np.ndarray | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict, int]:
    """(M1, M2, M3, the view's agreement numbers, instances kept) of one view."""
    stem = Path(name).stem
    m0_path = x.m0_dir / f"{stem}.png"
    m0 = read_mask(m0_path)
    m1 = x.renderer.mask(cam)
    img = load_image(survey, name, cam)
    if isinstance(x.inst, SuperpixelInstances):
        m2, kept = refine_with_labels(m1, x.inst.labels(img), cfg.beta)
    else:
        m2, kept = refine_with_instances(m1, x.inst.instances(img, cfg.instance_prompts), cfg.beta)
    if m0.shape != m1.shape:
        raise InputError(
            f"M0 mask {m0_path} is {m0.shape[::-1]} but the view is {m1.shape[::-1]}: rerun run_m0_and_depth"
        )
    if x.m3_source == "M0":
        # the paper's rule uses all of M0: the same record as trusted_m3's, so readers find every key
        return (
            m1,
            m2,
            m2 & m0,
            {"m0_m1_iou": round(iou(m0, m1), 4), "m0_evidence": 1.0, "m0_trusted": True},
            kept,
        )
    # the projected cloud's M0 counts where the dense reconstruction saw the pixel (its MVS holes get
    # photo-consistency); the surface M0 is closed, so all of it counts against M1 (cutting only where
    # stereo saw the pixel lowered M3 on zoo tuning 1 from 0.76 to 0.63), while M2's additions need
    # stereo support (the superpixels' additions lowered M3 below M1 on zoo tuning 0 and 7)
    seen = dense_seen(run, stem, m0.shape)
    if x.m3_source == "evidence_M0":
        against = x.against_bim(name, cam, m1 & ~m0)
        if x.gate is not None:
            vetoed = m1 & ~m0 & ~gate_keeps(x.gate, img, x.gate_threshold)
            if vetoed.any():  # the depth test casts the view's rays again: only where the gate vetoed
                against |= vetoed & x.in_front_or_unseen(name, cam, cfg.m3_gate_depth_tolerance)
        m3, view = evidence_m3(m2, m1, m0, against, seen, cfg.m3_min_agreement)
    elif x.m3_source == "photo_consistency":
        m3, view = trusted_m3(m2, m1, m0, seen, photo, cfg.m3_min_agreement)
    else:
        m3, view = trusted_m3(
            m2, m1, m0, np.ones_like(m1), np.ones_like(m1), cfg.m3_min_agreement, support=seen
        )
    return m1, m2, m3, view, kept


def merge_refined_masks(
    batches: Sequence[RefinedMasksBatch],
    priors: PriorsArtifact,
    cfg: PriorsConfig,
    run: RunFolder,
    *,
    wall_s: float = 0.0,
) -> PriorsArtifact:
    """The refined-masks artifact and ``priors/summary.json`` from the stage's batches (in survey order)."""
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    if not batches:
        raise InputError("merge_refined_masks needs at least one batch (a survey's batches are never empty)")
    first = batches[0]
    stage, m3_source, inst_name = first.stage, first.m3_source, first.instance_segmenter
    dirs = {k: run.mask_dir(k) for k in ("M1", "M2", "M3")}
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    summary_path = run.priors_dir / "summary.json"
    old_summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    agreement: dict[str, dict] = (
        dict(old_summary.get("views", {})) if old_summary.get("stage") == stage else {}
    )
    for b in batches:
        agreement.update(b.views)
    registered = {n for b in batches for n in b.registered}
    agreement = {n: v for n, v in sorted(agreement.items()) if n in registered}
    stats = [f for b in batches for f in b.fractions]
    ious = [v["m0_m1_iou"] for v in agreement.values()]
    untrusted = sorted(n for n, v in agreement.items() if v.get("m0_trusted") is False)
    write_json_atomic(
        summary_path,
        {
            "stage": stage,
            "m3_source": m3_source,
            "m3_min_agreement": cfg.m3_min_agreement,
            "median_m0_m1_iou": float(np.median(ious)) if ious else None,
            "m0_untrusted": untrusted,
            "views": agreement,
        },
    )
    art = priors.model_copy(deep=True)
    art.run_dir = str(run.root)
    art.mask_dirs.update({k: str(d.relative_to(run.root)) for k, d in dirs.items()})
    art.add_file("summary", summary_path)
    art.summary = dict(art.summary)
    art.summary.update(
        {
            "refined_stage": stage,
            "instance_segmenter": inst_name,
            "beta": cfg.beta,
            "m3_source": m3_source,
            "masks_computed": sum(b.computed for b in batches),
            "instances_kept": sum(b.instances_kept for b in batches),
            "median_m0_m1_iou": float(np.median(ious)) if ious else None,
            "m0_untrusted_views": len(untrusted),
            "mean_M1_fraction": float(np.mean([s[0] for s in stats])) if stats else None,
            "mean_M3_fraction": float(np.mean([s[1] for s in stats])) if stats else None,
            "masks_sha256": {
                **art.summary.get("masks_sha256", {}),
                **{k: sha256_tree(d, "*.png") for k, d in dirs.items()},
            },
        }
    )
    art.wall_s = wall_s
    run.note(priors={"instance_segmenter": inst_name, "refined_masks_stage": stage, "m3_source": m3_source})
    return art


def run_refined_masks(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    bim: BimArtifact,
    alignment: Any,
    priors: PriorsArtifact,
    cfg: PriorsConfig,
    run: RunFolder,
    stage: str = "coarse",
    segmenter: InstanceSegmenter | None = None,
) -> PriorsArtifact:
    """M1 from the BIM under ``alignment.stages[stage]``, M2 with instance masks (beta), M3 = M2 & M0.

    One batch of the whole survey; the flow maps ``refined_masks_batch`` over ``refined_masks_batches``."""
    t0 = time.perf_counter()
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    batch = refined_masks_batch(survey, recon, bim, alignment, priors, cfg, run, None, stage, segmenter)
    return merge_refined_masks([batch], priors, cfg, run, wall_s=time.perf_counter() - t0)
