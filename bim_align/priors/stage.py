"""The priors stages: M0 and calibrated inverse depth, then M1/M2/M3 from an alignment stage.

Outputs (run folder contract): ``priors/masks/{M0,M1,M2,M3}/<stem>.png`` (0/255),
``priors/depth/<stem>.npy`` (inverse depth float32 in SfM units, 0 = invalid; only for views whose
calibration passed), ``priors/calibration.json``, ``priors/summary.json`` (per view of the refined masks: ``m0_m1_iou``,
``m0_evidence``, ``m0_trusted``; ``median_m0_m1_iou``, ``m0_untrusted``) and ``priors/index.json`` (per-image input hashes:
an image whose output exists with the same input hash is skipped). Every product is at the SfM
camera's resolution; photos of another size are resized to it first.

``validate_models(cfg)`` checks every configured model file in milliseconds and is meant to run
before any long stage.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from pydantic import Field

from bim_align.artifacts import (
    Artifact,
    BimArtifact,
    BuildingCloudArtifact,
    DenseCloudArtifact,
    PriorsArtifact,
    ReconstructionArtifact,
    SurveyArtifact,
)
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.geometry import transform_points
from bim_align.hashing import sha256_bytes, sha256_file, sha256_tree
from bim_align.io.colmap import SparseModel, read_sparse_model
from bim_align.io.images import read_image
from bim_align.priors.calibration import ViewCalibration, calibrate_view
from bim_align.priors.config import PriorsConfig
from bim_align.priors.depth import OnnxDepthModel, check_depth_model, read_dense_inverse_depth
from bim_align.priors.instances import (
    InstanceSegmenter,
    OnnxPromptSegmenter,
    SuperpixelInstances,
    check_prompt_models,
)
from bim_align.priors.masks import (
    MeshMaskRenderer,
    iou,
    photo_consistent_masks,
    read_mask,
    refine_with_instances,
    refine_with_labels,
    trusted_m3,
    write_mask,
)
from bim_align.priors.models import load_names, read_signature, require_ranks
from bim_align.priors.segmentation import (
    BackgroundSegmenter,
    OnnxSemanticSegmenter,
    ProjectedCloudSegmenter,
    PromptBackgroundSegmenter,
    SyntheticLabelSegmenter,
    background_ids,
)
from bim_align.priors.surface import SurfaceSegmenter
from bim_align.run_folder import RunFolder, atomic_file, write_json_atomic

# --- choosing and validating models ---------------------------------------------------------------


def segmenter_kind(cfg: PriorsConfig) -> str:
    if cfg.segmenter != "auto":
        return cfg.segmenter
    if cfg.segmentation_model:
        return "onnx"
    if cfg.instance_encoder and cfg.instance_decoder:
        return "onnx_prompt"
    # the surface M0 beat the projected cloud on every zoo tuning site (benchmarks/masks.py)
    return "surface"


def instance_kind(cfg: PriorsConfig) -> str:
    if cfg.instance_segmenter != "auto":
        return cfg.instance_segmenter
    return "onnx" if cfg.instance_encoder and cfg.instance_decoder else "superpixels"


def depth_kind(cfg: PriorsConfig) -> str:
    if cfg.depth_source != "auto":
        return cfg.depth_source
    return "onnx" if cfg.depth_model else "dense"


def validate_models(cfg: PriorsConfig) -> dict[str, str]:
    """Check every model file the config will use; ``InputError`` naming the file if any is unusable.

    Reads only graph signatures and the name maps, so it takes milliseconds: the flow calls it
    before SfM. Returns {role: resolved path} of the files checked.
    """
    checked: dict[str, str] = {}
    seg, inst, dep = segmenter_kind(cfg), instance_kind(cfg), depth_kind(cfg)
    if seg == "onnx":
        if not cfg.segmentation_model or not cfg.segmentation_classes:
            raise InputError("priors.segmenter='onnx' needs priors.segmentation_model (an .onnx file) and "
                             "priors.segmentation_classes (a JSON list or {id: name} map)")
        sig = read_signature(cfg.segmentation_model, "segmentation")
        require_ranks(sig, "segmentation", first_input=(4,), first_output=(4,))
        names = load_names(cfg.segmentation_classes, "segmentation classes")
        if not background_ids(names, cfg.background_classes):
            raise InputError(f"segmentation classes {cfg.segmentation_classes}: no class matches the background "
                             f"classes {cfg.background_classes}; edit priors.background_classes or the class map")
        c = sig.outputs[0].shape[1]
        if isinstance(c, int) and c > 0 and max(names) >= c:
            raise InputError(f"segmentation model {cfg.segmentation_model} outputs {c} classes but "
                             f"{cfg.segmentation_classes} names id {max(names)}")
        checked.update(segmentation_model=str(Path(cfg.segmentation_model).resolve()),
                       segmentation_classes=str(Path(cfg.segmentation_classes).resolve()))
    if seg == "onnx_prompt" or inst == "onnx":
        if not (cfg.instance_encoder and cfg.instance_decoder and cfg.instance_vocabulary):
            raise InputError("the ONNX prompt segmenter needs priors.instance_encoder, priors.instance_decoder and "
                             "priors.instance_vocabulary (JSON list of the prompts baked into the decoder)")
        check_prompt_models(cfg.instance_encoder, cfg.instance_decoder)
        load_names(cfg.instance_vocabulary, "instance vocabulary")
        checked.update(instance_encoder=str(Path(cfg.instance_encoder).resolve()),
                       instance_decoder=str(Path(cfg.instance_decoder).resolve()),
                       instance_vocabulary=str(Path(cfg.instance_vocabulary).resolve()))
    if dep == "onnx":
        if not cfg.depth_model:
            raise InputError("priors.depth_source='onnx' needs priors.depth_model (an .onnx file)")
        check_depth_model(cfg.depth_model)
        checked["depth_model"] = str(Path(cfg.depth_model).resolve())
    return checked


def make_instance_segmenter(cfg: PriorsConfig) -> InstanceSegmenter:
    if instance_kind(cfg) == "onnx":
        validate_models(cfg)
        return OnnxPromptSegmenter(cfg.instance_encoder, cfg.instance_decoder, cfg.instance_vocabulary,
                                   input_size=cfg.instance_input_size, mean=cfg.segmentation_mean,
                                   std=cfg.segmentation_std, score_threshold=cfg.instance_score_threshold)
    return SuperpixelInstances(cfg.superpixel_scale, cfg.superpixel_min_size_fraction)


def make_segmenter(cfg: PriorsConfig, sparse: SparseModel | None = None, dense_ply: Path | None = None,
                   building_ply: Path | None = None, depth_dir: Path | None = None) -> BackgroundSegmenter:
    """The configured M0 segmenter ('synthetic_labels' is built by the caller: it needs the survey folder)."""
    kind = segmenter_kind(cfg)
    if kind == "onnx":
        validate_models(cfg)
        return OnnxSemanticSegmenter(cfg.segmentation_model, cfg.segmentation_classes, cfg.background_classes,
                                     cfg.segmentation_input_size, cfg.segmentation_mean, cfg.segmentation_std)
    if kind == "onnx_prompt":
        return PromptBackgroundSegmenter(make_instance_segmenter(cfg.model_copy(update={"instance_segmenter": "onnx"})),
                                         cfg.background_classes)
    if kind == "projected_cloud":
        if sparse is None or building_ply is None:
            raise InputError("the projected-cloud segmenter needs the SfM model and dense/building.ply")
        dense = read_points(dense_ply) if dense_ply is not None and dense_ply.is_file() else None
        return ProjectedCloudSegmenter(read_points(building_ply), dense, sparse.cameras, cfg.projection_close_factor,
                                       cfg.projection_depth_tolerance)
    if kind == "surface":
        if sparse is None or building_ply is None:
            raise InputError("the surface segmenter needs the SfM model and dense/building.ply")
        return SurfaceSegmenter(read_points(building_ply), sparse.cameras, depth_dir, cfg.surface_cell_factor,
                                cfg.surface_closing_cells, cfg.surface_depth_tolerance)
    raise InputError(f"priors.segmenter='{kind}' must be passed in as a segmenter object "
                     "(SyntheticLabelSegmenter(survey_dir)); it is for tests and the demo only")


# --- inputs ---------------------------------------------------------------------------------------


def read_points(path: str | Path) -> np.ndarray:
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(f"point cloud {p} is missing: rerun the stage that writes it")
    pts = np.asarray(o3d.io.read_point_cloud(str(p)).points, np.float64)
    if len(pts) == 0:
        raise InputError(f"point cloud {p} has no points")
    return pts


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"BIM mesh {p} is missing: rerun the BIM stage")
    m = trimesh.load(str(p), force="mesh", process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def _file(art: Any, keys: tuple[str, ...], suffix: str, fallback: Path) -> Path:
    """A file an upstream artifact names (by key, else by name ending), else the contract path."""
    files = getattr(art, "files", {}) or {}
    for k in keys:
        if k in files:
            return art.path(k)
    for k, ref in files.items():
        if ref.path.endswith(suffix):
            return art.path(k)
    return fallback


def _sfm_dir(recon: ReconstructionArtifact) -> Path:
    p = _file(recon, ("images",), "images.bin", Path(recon.run_dir) / "sfm" / "images.bin")
    return p.parent


def load_image(survey: SurveyArtifact, name: str, cam: Camera | None) -> np.ndarray:
    """RGB uint8 at the camera's resolution, decoded straight to it (``io.images.read_image``)."""
    return read_image(Path(survey.image_dir) / name, (cam.width, cam.height) if cam is not None else None)


class _Index:
    """``priors/index.json``: output key -> hash of the inputs it was made from.

    Batches of one stage may write it at the same time (mapped tasks): every write re-reads the file
    under an ``flock`` and adds this process's entries, so none is lost."""

    def __init__(self, path: Path):
        self.path = path
        self.data: dict[str, str] = self._read()
        self.mine: dict[str, str] = {}

    def _read(self) -> dict[str, str]:
        return json.loads(self.path.read_text()) if self.path.is_file() else {}

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing drops the flock

    def fresh(self, key: str, h: str, *outputs: Path) -> bool:
        return self.data.get(key) == h and all(p.is_file() for p in outputs)

    def set(self, key: str, h: str) -> None:
        self.data[key] = self.mine[key] = h
        self.save()  # after every image: an interrupted stage keeps what it finished

    def save(self) -> None:
        with self._locked():
            self.data = {**self._read(), **self.mine}
            write_json_atomic(self.path, dict(sorted(self.data.items())))


def _dense_seen(run: RunFolder, stem: str, shape: tuple[int, ...]) -> np.ndarray:
    """Pixels the dense stage measured a depth for (its depth map > 0); everywhere when there is no map."""
    p = run.dense_dir / "depth" / f"{stem}.npy"
    if not p.is_file():
        return np.ones(shape, bool)
    z = np.load(p)
    if z.shape != tuple(shape):
        z = cv2.resize(z.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return np.isfinite(z) & (z > 0)


def _h(*parts: Any) -> str:
    return sha256_bytes(json.dumps(parts, sort_keys=True, default=str).encode())


def _file_hash(p: Path | None) -> str:
    return sha256_file(p) if p is not None and p.is_file() else "none"


def _segmenter_key(seg: Any, cfg: PriorsConfig, dense_ply: Path | None, building_ply: Path | None) -> str:
    """What an M0 mask depends on besides its image and camera."""
    models = {k: _file_hash(Path(v)) for k, v in validate_models(cfg).items() if not k.startswith("depth")}
    extra: dict[str, Any] = {}
    if isinstance(seg, ProjectedCloudSegmenter):
        extra = {"building": _file_hash(building_ply), "dense": _file_hash(dense_ply),
                 "close": cfg.projection_close_factor, "tol": cfg.projection_depth_tolerance}
    elif isinstance(seg, SurfaceSegmenter):
        depth = sorted(seg.depth_dir.glob("*.npy")) if seg.depth_dir is not None and seg.depth_dir.is_dir() else []
        extra = {"building": _file_hash(building_ply), "depth": sha256_bytes("".join(_file_hash(p) for p in depth).encode()),
                 "cell": cfg.surface_cell_factor, "closing": cfg.surface_closing_cells, "tol": cfg.surface_depth_tolerance}
    elif isinstance(seg, (OnnxSemanticSegmenter, PromptBackgroundSegmenter)):
        extra = {"models": models, "size": [cfg.segmentation_input_size, cfg.instance_input_size],
                 "norm": [cfg.segmentation_mean, cfg.segmentation_std], "score": cfg.instance_score_threshold}
    return _h(getattr(seg, "name", type(seg).__name__), cfg.background_classes, extra)


# --- stage 1: M0 and depth ------------------------------------------------------------------------


class M0DepthBatch(Artifact):
    """What ``m0_depth_batch`` made of one batch of images: its masks and depth maps (``files``:
    ``M0/<stem>``, ``depth/<stem>``, so a cached batch whose files changed is recomputed) and the
    per-view calibrations for ``merge_m0_depth`` (which writes ``priors/calibration.json``)."""

    names: list[str]
    """The images of the batch, in survey order."""
    segmenter: str
    """The M0 segmenter's name."""
    depth_source: str
    """The depth model's name (or ``dense_depth_maps``)."""
    calibrations: list[ViewCalibration] = Field(default_factory=list)
    """One per registered image of the batch."""
    computed: dict[str, int] = Field(default_factory=lambda: {"M0": 0, "depth": 0})
    """How many masks and depth maps were computed (not found fresh)."""
    unregistered: list[str] = Field(default_factory=list)
    """Images of the batch that SfM did not register (no M0, no depth)."""


class _M0Inputs:
    """What every image of the M0/depth stage shares: the sparse model, the segmenter, the keys."""

    def __init__(self, survey: SurveyArtifact, recon: ReconstructionArtifact, dense: DenseCloudArtifact | None,
                 building: BuildingCloudArtifact | None, cfg: PriorsConfig, run: RunFolder,
                 segmenter: BackgroundSegmenter | None, depth_model: OnnxDepthModel | None):
        validate_models(cfg)
        self.cfg = cfg
        sfm_dir = _sfm_dir(recon)
        self.sparse = read_sparse_model(sfm_dir)
        self.sfm_hash = sha256_tree(sfm_dir)
        dense_ply = _file(dense, ("dense",), "dense.ply", run.dense_ply) if dense is not None else None
        building_ply = _file(building, ("building",), "building.ply", run.building_ply) if building is not None \
            else run.building_ply
        self.dense_depth_dir = (Path(dense.run_dir) / dense.depth_dir) if dense is not None and dense.depth_dir \
            else run.dense_dir / "depth"
        if segmenter is None and segmenter_kind(cfg) == "synthetic_labels":
            segmenter = SyntheticLabelSegmenter(Path(survey.image_dir).parent)  # the survey layout: images/ in its root
        if segmenter is None:
            segmenter = make_segmenter(cfg, self.sparse, dense_ply, building_ply, self.dense_depth_dir)
        self.segmenter = segmenter
        self.seg_key = _segmenter_key(segmenter, cfg, dense_ply, building_ply)
        self.dkind = depth_kind(cfg)
        if self.dkind == "onnx" and depth_model is None:
            depth_model = OnnxDepthModel(cfg.depth_model, cfg.depth_input_size, cfg.depth_mean, cfg.depth_std)
        self.depth_model = depth_model
        self.depth_name = depth_model.name if self.dkind == "onnx" and depth_model is not None else "dense_depth_maps"
        self.depth_key = _h(self.depth_name, _file_hash(Path(cfg.depth_model)) if self.dkind == "onnx" else "",
                            cfg.min_calibration_points, cfg.max_calibration_residual,
                            cfg.calibration_inlier_threshold, cfg.calibration_iterations, cfg.depth_input_size,
                            cfg.depth_mean, cfg.depth_std)
        self.m0_dir, self.depth_dir = run.mask_dir("M0"), run.depth_dir
        self.calib_path = run.priors_dir / "calibration.json"


def m0_depth_batch(survey: SurveyArtifact, recon: ReconstructionArtifact, dense: DenseCloudArtifact | None,
                   building: BuildingCloudArtifact | None, cfg: PriorsConfig, run: RunFolder,
                   names: Sequence[str] | None = None, segmenter: BackgroundSegmenter | None = None, *,
                   depth_model: OnnxDepthModel | None = None, _inputs: _M0Inputs | None = None) -> M0DepthBatch:
    """M0 and calibrated depth for the survey images ``names`` (all when None); cached per image.

    Batches of one survey may run at the same time (other processes, other machines on a shared run
    folder): each writes only its own images' files, and ``priors/index.json`` is merged under a lock.
    """
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    x = _inputs or _M0Inputs(survey, recon, dense, building, cfg, run, segmenter, depth_model)
    wanted = set(names) if names is not None else None
    records = [r for r in survey.images if wanted is None or r.name in wanted]
    if wanted is not None and len(records) != len(wanted):
        missing = sorted(wanted - {r.name for r in records})
        raise InputError(f"images {', '.join(missing[:5])} are not in the survey {survey.image_dir}: "
                         "batch the survey's own image names")
    x.m0_dir.mkdir(parents=True, exist_ok=True)
    x.depth_dir.mkdir(parents=True, exist_ok=True)
    index = _Index(run.priors_dir / "index.json")
    old_calib = {c["image"]: c for c in json.loads(x.calib_path.read_text()).get("views", [])} \
        if x.calib_path.is_file() else {}
    out_batch = M0DepthBatch(run_dir=str(run.root), names=[r.name for r in records], segmenter=x.segmenter.name,
                             depth_source=x.depth_name)
    calib, computed, sparse = out_batch.calibrations, out_batch.computed, x.sparse
    for rec in records:
        name = rec.name
        cam = sparse.cameras.get(name)
        if cam is None:
            out_batch.unregistered.append(name)
            continue
        stem = Path(name).stem
        cam_key = _h(cam.to_json(), x.sfm_hash)
        img = None
        # M0
        out = x.m0_dir / f"{stem}.png"
        h = _h(x.seg_key, rec.sha256, cam_key)
        if not index.fresh(f"M0/{stem}", h, out):
            img = load_image(survey, name, cam)
            write_mask(out, x.segmenter.segment(img, name))
            index.set(f"M0/{stem}", h)
            computed["M0"] += 1
        out_batch.add_file(f"M0/{stem}", out)
        # depth
        out = x.depth_dir / f"{stem}.npy"
        dense_map = x.dense_depth_dir / f"{stem}.npy"
        h = _h(x.depth_key, rec.sha256, cam_key, _file_hash(dense_map) if x.dkind == "dense" else "")
        prev = old_calib.get(name)
        if index.fresh(f"depth/{stem}", h) and prev is not None and (out.is_file() or not prev["ok"]):
            calib.append(ViewCalibration.model_validate(prev))
            if out.is_file():
                out_batch.add_file(f"depth/{stem}", out)
            continue
        pts = sparse.points[sparse.visibility.get(name, np.zeros(0, np.int64))]
        obs = sparse.observations.get(name)
        obs = obs if obs is not None and len(obs) == len(pts) else None
        kw = {"min_points": cfg.min_calibration_points, "max_residual": cfg.max_calibration_residual,
              "inlier_threshold": cfg.calibration_inlier_threshold, "iterations": cfg.calibration_iterations}
        if x.dkind == "onnx":
            img = load_image(survey, name, cam) if img is None else img
            pred = x.depth_model.predict(img)
            c = calibrate_view(pred, cam, pts, pixels=obs, **kw)
            inv = np.clip(c.scale * pred + c.shift, 0, None).astype(np.float32) if c.ok else None
        elif not dense_map.is_file():
            c = ViewCalibration(image=name, ok=False, reason=f"no dense depth map {dense_map.name}")
            inv = None
        else:
            # metric already (SfM units): the fit only checks it, the map is kept as it is
            inv = read_dense_inverse_depth(dense_map, (cam.height, cam.width))
            c = calibrate_view(inv, cam, pts, valid=inv > 0, pixels=obs, **kw)
            inv = inv if c.ok else None
        if inv is not None:
            with atomic_file(out) as tmp, open(tmp, "wb") as fh:
                np.save(fh, inv)
            out_batch.add_file(f"depth/{stem}", out)
        elif out.is_file():
            out.unlink()
        calib.append(c)
        index.set(f"depth/{stem}", h)
        computed["depth"] += 1
    return out_batch


def merge_m0_depth(batches: Sequence[M0DepthBatch], run: RunFolder, *, wall_s: float = 0.0) -> PriorsArtifact:
    """The stage's artifact and ``priors/calibration.json`` from its batches (in survey order)."""
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    if not batches:
        raise InputError("merge_m0_depth needs at least one batch (a survey's batches are never empty)")
    segmenter, depth_name = batches[0].segmenter, batches[0].depth_source
    calib = [c for b in batches for c in b.calibrations]
    computed = {k: sum(b.computed.get(k, 0) for b in batches) for k in ("M0", "depth")}
    unregistered = [n for b in batches for n in b.unregistered]
    m0_dir, depth_dir = run.mask_dir("M0"), run.depth_dir
    m0_dir.mkdir(parents=True, exist_ok=True)
    depth_dir.mkdir(parents=True, exist_ok=True)
    calib_path = run.priors_dir / "calibration.json"
    dropped = {c.image: c.reason for c in calib if not c.ok}
    write_json_atomic(calib_path, {"depth_source": depth_name, "applied_affine": depth_name != "dense_depth_maps",
                                   "views": [c.model_dump(mode="json") for c in calib], "dropped": dropped})
    art = PriorsArtifact(run_dir=str(run.root), segmenter=segmenter, depth_source=depth_name,
                         mask_dirs={"M0": str(m0_dir.relative_to(run.root))},
                         depth_dir=str(depth_dir.relative_to(run.root)), dropped_depth_views=dropped)
    art.add_file("calibration", calib_path)
    ok = [c for c in calib if c.ok]
    art.summary = {
        "n_views": len(calib), "n_depth_ok": len(ok), "n_depth_dropped": len(dropped),
        "computed": computed, "unregistered": unregistered,
        "median_calibration_residual": float(np.median([c.residual for c in ok])) if ok else None,
        "masks_sha256": {"M0": sha256_tree(m0_dir, "*.png")}, "depth_sha256": sha256_tree(depth_dir, "*.npy"),
    }
    art.wall_s = wall_s
    run.note(priors={"segmenter": art.segmenter, "depth_source": art.depth_source})
    return art


def run_m0_and_depth(survey: SurveyArtifact, recon: ReconstructionArtifact, dense: DenseCloudArtifact | None,
                     building: BuildingCloudArtifact | None, cfg: PriorsConfig, run: RunFolder,
                     segmenter: BackgroundSegmenter | None = None, *, depth_model: OnnxDepthModel | None = None
                     ) -> PriorsArtifact:
    """M0 for every registered image, and calibrated inverse depth; cached per image.

    One batch of the whole survey; the flow maps ``m0_depth_batch`` over batches instead (the same
    files and artifact). Stage records in run.json belong to the orchestrator (the flow, a benchmark)."""
    t0 = time.perf_counter()
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    batch = m0_depth_batch(survey, recon, dense, building, cfg, run, None, segmenter, depth_model=depth_model)
    return merge_m0_depth([batch], run, wall_s=time.perf_counter() - t0)


# --- stage 2: M1, M2, M3 --------------------------------------------------------------------------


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
    return cfg.m3_source if cfg.m3_source != "auto" else \
        {"projected_cloud": "photo_consistency", "surface": "trusted_M0"}.get(priors.segmenter, "M0")


def refined_masks_batches(names: Sequence[str], cfg: PriorsConfig, priors: PriorsArtifact,
                          batch_size: int) -> list[list[str]]:
    """How ``refined_masks_batch`` may be mapped over the survey: batches of ``batch_size``, or one batch
    of all images when M3 is cut by photo-consistency (every view's mask depends on every image)."""
    from bim_align.scaleout import image_batches

    if resolved_m3_source(cfg, priors) == "photo_consistency":
        return [list(names)]
    return image_batches(names, batch_size)


class _RefinedInputs:
    """What every image of the refined-masks stage shares: the sparse model, the posed BIM, the keys."""

    def __init__(self, survey: SurveyArtifact, recon: ReconstructionArtifact, bim: BimArtifact, alignment: Any,
                 priors: PriorsArtifact, cfg: PriorsConfig, run: RunFolder, stage: str,
                 segmenter: InstanceSegmenter | None):
        stages = getattr(alignment, "stages", {}) or {}
        if stage not in stages:
            raise InputError(f"alignment has no stage '{stage}' (it has {sorted(stages)}): run that stage first")
        T = np.asarray(stages[stage], np.float64)
        sfm_dir = _sfm_dir(recon)
        self.sparse = read_sparse_model(sfm_dir)
        bim_path = _file(bim, ("mesh", "bim"), "bim.ply", run.root / "bim" / "bim.ply")
        V, F = read_mesh(bim_path)
        self.renderer = MeshMaskRenderer(transform_points(T, V), F)
        self.inst = segmenter if segmenter is not None else make_instance_segmenter(cfg)
        inst_key = _h(self.inst.name, {k: _file_hash(Path(v)) for k, v in validate_models(cfg).items()
                                       if k.startswith("instance")}, cfg.instance_prompts, cfg.instance_score_threshold)
        self.m3_source = resolved_m3_source(cfg, priors)
        base_key = _h(T.tolist(), sha256_file(bim_path), sha256_tree(sfm_dir), inst_key, cfg.beta, self.m3_source,
                      cfg.m3_min_agreement)
        if self.m3_source == "photo_consistency":  # every view's mask depends on every image
            base_key = _h(base_key, sorted((r.name, r.sha256) for r in survey.images), cfg.photo_tolerance,
                          cfg.photo_blur_px, cfg.photo_min_views)
        self.base_key = base_key
        self.m0_dir = Path(priors.run_dir) / priors.mask_dirs.get("M0", "priors/masks/M0")
        self.dirs = {k: run.mask_dir(k) for k in ("M1", "M2", "M3")}


def refined_masks_batch(survey: SurveyArtifact, recon: ReconstructionArtifact, bim: BimArtifact, alignment: Any,
                        priors: PriorsArtifact, cfg: PriorsConfig, run: RunFolder, names: Sequence[str] | None = None,
                        stage: str = "coarse", segmenter: InstanceSegmenter | None = None) -> RefinedMasksBatch:
    """M1 from the BIM under ``alignment.stages[stage]``, M2 with instance masks (beta), M3 = M2 & M0, for
    the survey images ``names`` (all when None); cached per image. With ``m3_source`` photo_consistency
    a batch must hold every image (``refined_masks_batches``)."""
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    x = _RefinedInputs(survey, recon, bim, alignment, priors, cfg, run, stage, segmenter)
    sparse, dirs, inst, m3_source = x.sparse, x.dirs, x.inst, x.m3_source
    wanted = set(names) if names is not None else None
    records = [r for r in survey.images if wanted is None or r.name in wanted]
    if wanted is not None and len(records) != len(wanted):
        raise InputError(f"images {', '.join(sorted(wanted - {r.name for r in records})[:5])} are not in the survey "
                         f"{survey.image_dir}: batch the survey's own image names")
    registered = [(rec, sparse.cameras[rec.name]) for rec in records if rec.name in sparse.cameras]
    if m3_source == "photo_consistency" and len(records) != len(survey.images):
        raise InputError("M3 by photo-consistency needs every image in one batch: use refined_masks_batches")
    for d in dirs.values():
        d.mkdir(parents=True, exist_ok=True)
    index = _Index(run.priors_dir / "index.json")
    out = RefinedMasksBatch(run_dir=str(run.root), names=[r.name for r in records],
                            registered=[r.name for r, _ in registered], stage=stage, instance_segmenter=inst.name,
                            m3_source=m3_source)

    def key(rec: Any, cam: Camera) -> str:
        return _h(x.base_key, rec.sha256, cam.to_json(), _file_hash(x.m0_dir / f"{Path(rec.name).stem}.png"))

    def outputs(rec: Any) -> list[Path]:
        return [dirs[k] / f"{Path(rec.name).stem}.png" for k in ("M1", "M2", "M3")]

    photo: dict[str, np.ndarray] = {}
    if m3_source == "photo_consistency" and not all(index.fresh(f"masks/{Path(r.name).stem}", key(r, c), *outputs(r))
                                                    for r, c in registered):
        pc = photo_consistent_masks(x.renderer, [c for _, c in registered],
                                    [load_image(survey, r.name, c) for r, c in registered],
                                    cfg.photo_tolerance, cfg.photo_blur_px, cfg.photo_min_views)
        photo = {r.name: m for (r, _), m in zip(registered, pc)}
    for rec, cam in registered:
        stem = Path(rec.name).stem
        m0_path = x.m0_dir / f"{stem}.png"
        h = key(rec, cam)
        outs = outputs(rec)
        if not index.fresh(f"masks/{stem}", h, *outs):
            m0 = read_mask(m0_path)
            m1 = x.renderer.mask(cam)
            img = load_image(survey, rec.name, cam)
            if isinstance(inst, SuperpixelInstances):
                m2, kept = refine_with_labels(m1, inst.labels(img), cfg.beta)
            else:
                m2, kept = refine_with_instances(m1, inst.instances(img, cfg.instance_prompts), cfg.beta)
            if m0.shape != m1.shape:
                raise InputError(f"M0 mask {m0_path} is {m0.shape[::-1]} but the view is {m1.shape[::-1]}: "
                                 "rerun run_m0_and_depth")
            if m3_source == "M0":
                m3, view = m2 & m0, {"m0_m1_iou": round(iou(m0, m1), 4)}
            else:
                # the projected cloud's M0 counts where the dense reconstruction saw the pixel (its MVS
                # holes get photo-consistency); the surface M0 is closed, so all of it counts (cutting
                # only where stereo saw the pixel lowered M3 on zoo tuning 1 from 0.76 to 0.63). A view
                # whose M0 disagrees with M1 falls back to photo-consistency or to M2 itself.
                pc = m3_source == "photo_consistency"
                evidence = _dense_seen(run, stem, m0.shape) if pc else np.ones_like(m2)
                fallback = photo[rec.name] if pc else np.ones_like(m2)
                m3, view = trusted_m3(m2, m1, m0, evidence, fallback, cfg.m3_min_agreement)
            out.views[rec.name] = view
            for p, m in zip(outs, (m1, m2, m3)):
                write_mask(p, m)
            index.set(f"masks/{stem}", h)
            out.computed += 1
            out.instances_kept += kept
            out.fractions.append([float(m1.mean()), float(m3.mean())])
        for k, p in zip(("M1", "M2", "M3"), outs):
            out.add_file(f"{k}/{stem}", p)
    return out


def merge_refined_masks(batches: Sequence[RefinedMasksBatch], priors: PriorsArtifact, cfg: PriorsConfig,
                        run: RunFolder, *, wall_s: float = 0.0) -> PriorsArtifact:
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
    agreement: dict[str, dict] = dict(old_summary.get("views", {})) if old_summary.get("stage") == stage else {}
    for b in batches:
        agreement.update(b.views)
    registered = {n for b in batches for n in b.registered}
    agreement = {n: v for n, v in sorted(agreement.items()) if n in registered}
    stats = [f for b in batches for f in b.fractions]
    ious = [v["m0_m1_iou"] for v in agreement.values()]
    untrusted = sorted(n for n, v in agreement.items() if v.get("m0_trusted") is False)
    write_json_atomic(summary_path, {
        "stage": stage, "m3_source": m3_source, "m3_min_agreement": cfg.m3_min_agreement,
        "median_m0_m1_iou": float(np.median(ious)) if ious else None, "m0_untrusted": untrusted,
        "views": agreement})
    art = priors.model_copy(deep=True)
    art.run_dir = str(run.root)
    art.mask_dirs.update({k: str(d.relative_to(run.root)) for k, d in dirs.items()})
    art.add_file("summary", summary_path)
    art.summary = dict(art.summary)
    art.summary.update({
        "refined_stage": stage, "instance_segmenter": inst_name, "beta": cfg.beta, "m3_source": m3_source,
        "masks_computed": sum(b.computed for b in batches), "instances_kept": sum(b.instances_kept for b in batches),
        "median_m0_m1_iou": float(np.median(ious)) if ious else None, "m0_untrusted_views": len(untrusted),
        "mean_M1_fraction": float(np.mean([s[0] for s in stats])) if stats else None,
        "mean_M3_fraction": float(np.mean([s[1] for s in stats])) if stats else None,
        "masks_sha256": {**art.summary.get("masks_sha256", {}),
                         **{k: sha256_tree(d, "*.png") for k, d in dirs.items()}},
    })
    art.wall_s = wall_s
    run.note(priors={"instance_segmenter": inst_name, "refined_masks_stage": stage, "m3_source": m3_source})
    return art


def run_refined_masks(survey: SurveyArtifact, recon: ReconstructionArtifact, bim: BimArtifact, alignment: Any,
                      priors: PriorsArtifact, cfg: PriorsConfig, run: RunFolder, stage: str = "coarse",
                      segmenter: InstanceSegmenter | None = None) -> PriorsArtifact:
    """M1 from the BIM under ``alignment.stages[stage]``, M2 with instance masks (beta), M3 = M2 & M0.

    One batch of the whole survey; the flow maps ``refined_masks_batch`` over ``refined_masks_batches``."""
    t0 = time.perf_counter()
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    batch = refined_masks_batch(survey, recon, bim, alignment, priors, cfg, run, None, stage, segmenter)
    return merge_refined_masks([batch], priors, cfg, run, wall_s=time.perf_counter() - t0)
