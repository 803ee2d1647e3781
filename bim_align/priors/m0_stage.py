"""Stage 1 of the priors: M0 and calibrated inverse depth per registered image (see ``priors.stage``)."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from pydantic import Field

from bim_align.artifacts import (
    Artifact,
    BuildingCloudArtifact,
    DenseCloudArtifact,
    PriorsArtifact,
    ReconstructionArtifact,
    SurveyArtifact,
)
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.hashing import sha256_tree
from bim_align.io.colmap import read_sparse_model
from bim_align.priors.calibration import ViewCalibration, calibrate_view
from bim_align.priors.config import PriorsConfig
from bim_align.priors.depth import OnnxDepthModel, read_dense_inverse_depth
from bim_align.priors.inputs import (
    InputIndex,
    artifact_file,
    file_hash,
    input_hash,
    load_image,
    sfm_dir,
    shared,
    working_camera,
)
from bim_align.priors.masks import write_mask
from bim_align.priors.model_choice import depth_kind, segmenter_kind, validate_models
from bim_align.priors.segmentation import (
    BackgroundSegmenter,
    SegmenterInputs,
    build_segmenter,
    segmenter_cache_token,
)
from bim_align.run_folder import RunFolder, atomic_file, write_json_atomic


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
    m0_gate: str | None = None
    """The surface M0's gate model (file name), if it had one."""
    gate_counts: list[int] = Field(default_factory=lambda: [0, 0])
    """[surface-model pixels, those the gate vetoed] over the M0 masks this batch computed."""
    calibrations: list[ViewCalibration] = Field(default_factory=list)
    """One per registered image of the batch."""
    computed: dict[str, int] = Field(default_factory=lambda: {"M0": 0, "depth": 0})
    """How many masks and depth maps were computed (not found fresh)."""
    unregistered: list[str] = Field(default_factory=list)
    """Images of the batch that SfM did not register (no M0, no depth)."""
    cameras: dict[str, dict] = Field(default_factory=dict)
    """Image -> the camera its mask and depth map are stored for (``Camera.to_json``: the SfM camera at the
    working size, ``PriorsConfig.max_long_side``); ``merge_m0_depth`` writes them to ``priors/cameras.json``."""
    ground_plane: list[float] | None = None
    """The building stage's ground plane (a, b, c, d), handed on to the refined masks (``evidence_m3``)."""


class _M0Inputs:
    """What every image of the M0/depth stage shares: the sparse model, the segmenter, the keys."""

    def __init__(
        self,
        survey: SurveyArtifact,
        recon: ReconstructionArtifact,
        dense: DenseCloudArtifact | None,
        building: BuildingCloudArtifact | None,
        cfg: PriorsConfig,
        run: RunFolder,
        segmenter: BackgroundSegmenter | None,
        depth_model: OnnxDepthModel | None,
    ):
        validate_models(cfg)
        self.cfg = cfg
        sfm, dense_ply, building_ply, self.dense_depth_dir = _input_paths(recon, dense, building, run)
        self.sparse = read_sparse_model(sfm)
        self.sfm_hash = sha256_tree(sfm)
        # the survey layout: images/ in its root (a synthetic survey's labels are there too)
        inputs = SegmenterInputs(
            cfg, self.sparse, dense_ply, building_ply, self.dense_depth_dir, Path(survey.image_dir).parent
        )
        self.segmenter = segmenter if segmenter is not None else build_segmenter(segmenter_kind(cfg), inputs)
        self.seg_key = segmenter_cache_token(self.segmenter, inputs)
        self.dkind = depth_kind(cfg)
        if self.dkind == "onnx" and depth_model is None:
            depth_model = OnnxDepthModel(cfg.depth_model, cfg.depth_input_size, cfg.depth_mean, cfg.depth_std)
        self.depth_model = depth_model
        self.depth_name = (
            depth_model.name if self.dkind == "onnx" and depth_model is not None else "dense_depth_maps"
        )
        self.depth_key = input_hash(
            self.depth_name,
            file_hash(Path(cfg.depth_model)) if self.dkind == "onnx" else "",
            cfg.min_calibration_points,
            cfg.max_calibration_residual,
            cfg.calibration_inlier_threshold,
            cfg.calibration_iterations,
            cfg.depth_input_size,
            cfg.depth_mean,
            cfg.depth_std,
        )
        self.m0_dir, self.depth_dir = run.mask_dir("M0"), run.depth_dir
        self.calib_path = run.priors_dir / "calibration.json"


def _input_paths(
    recon: ReconstructionArtifact,
    dense: DenseCloudArtifact | None,
    building: BuildingCloudArtifact | None,
    run: RunFolder,
) -> tuple[Path, Path | None, Path, Path]:
    """(SfM folder, dense cloud, building cloud, the dense stage's depth maps) the stage reads."""
    dense_ply = artifact_file(dense, "dense", run.dense_ply) if dense is not None else None
    building_ply = (
        artifact_file(building, "building", run.building_ply) if building is not None else run.building_ply
    )
    depth_dir = (
        (Path(dense.run_dir) / dense.depth_dir)
        if dense is not None and dense.depth_dir
        else run.dense_dir / "depth"
    )
    return sfm_dir(recon), dense_ply, building_ply, depth_dir


def shared_inputs(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    dense: DenseCloudArtifact | None,
    building: BuildingCloudArtifact | None,
    cfg: PriorsConfig,
    run: RunFolder,
) -> _M0Inputs:
    """The inputs every batch of one survey shares (``inputs.shared``), keyed by every file they are built
    from: the SfM model, the dense and building clouds, the dense depth maps, and the config."""
    sfm, dense_ply, building_ply, depth_dir = _input_paths(recon, dense, building, run)
    key = input_hash(
        str(run.root),
        survey.image_dir,
        sha256_tree(sfm),
        file_hash(dense_ply),
        file_hash(building_ply),
        sha256_tree(depth_dir, "*.npy") if depth_dir.is_dir() else "none",
        cfg.model_dump(mode="json"),
    )
    return shared(
        "m0-and-depth", key, lambda: _M0Inputs(survey, recon, dense, building, cfg, run, None, None)
    )


def _on_grid(mask: np.ndarray, cam: Camera) -> np.ndarray:
    """A segmenter's mask on the working camera's grid (a segmenter may answer at its own size)."""
    if mask.shape == (cam.height, cam.width):
        return mask
    return cv2.resize(mask.astype(np.uint8), (cam.width, cam.height), interpolation=cv2.INTER_NEAREST) > 0


def _calibrated_depth(
    x: _M0Inputs, name: str, cam: Camera, dense_map: Path, img: np.ndarray | None
) -> tuple[ViewCalibration, np.ndarray | None]:
    """One view's calibration against its SfM points, and its inverse depth when the calibration passed."""
    cfg, sparse = x.cfg, x.sparse
    pts = sparse.points[sparse.visibility.get(name, np.zeros(0, np.int64))]
    obs = sparse.observations.get(name)
    # SfM keypoints are on the SfM camera's grid; the working camera is that grid scaled
    obs = obs * (cam.width / sparse.cameras[name].width) if obs is not None and len(obs) == len(pts) else None
    kw = {
        "min_points": cfg.min_calibration_points,
        "max_residual": cfg.max_calibration_residual,
        "inlier_threshold": cfg.calibration_inlier_threshold,
        "iterations": cfg.calibration_iterations,
    }
    if x.dkind == "onnx":
        pred = x.depth_model.predict(img)
        c = calibrate_view(pred, cam, pts, pixels=obs, **kw)
        return c, (np.clip(c.scale * pred + c.shift, 0, None).astype(np.float32) if c.ok else None)
    if not dense_map.is_file():
        return ViewCalibration(image=name, ok=False, reason=f"no dense depth map {dense_map.name}"), None
    # metric already (SfM units): the fit only checks it, the map is kept as it is
    inv = read_dense_inverse_depth(dense_map, (cam.height, cam.width))
    c = calibrate_view(inv, cam, pts, valid=inv > 0, pixels=obs, **kw)
    return c, (inv if c.ok else None)


def m0_depth_batch(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    dense: DenseCloudArtifact | None,
    building: BuildingCloudArtifact | None,
    cfg: PriorsConfig,
    run: RunFolder,
    names: Sequence[str] | None = None,
    segmenter: BackgroundSegmenter | None = None,
    *,
    depth_model: OnnxDepthModel | None = None,
    _inputs: _M0Inputs | None = None,
) -> M0DepthBatch:
    """M0 and calibrated depth for the survey images ``names`` (all when None); cached per image.

    Batches of one survey may run at the same time (other processes, other machines on a shared run
    folder): each writes only its own images' files, and ``priors/index.json`` is merged under a lock.
    """
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    if _inputs is not None:
        x = _inputs
    elif segmenter is None and depth_model is None:
        x = shared_inputs(survey, recon, dense, building, cfg, run)
    else:  # objects the caller built: their state is not in any key
        x = _M0Inputs(survey, recon, dense, building, cfg, run, segmenter, depth_model)
    wanted = set(names) if names is not None else None
    records = [r for r in survey.images if wanted is None or r.name in wanted]
    if wanted is not None and len(records) != len(wanted):
        missing = sorted(wanted - {r.name for r in records})
        raise InputError(
            f"images {', '.join(missing[:5])} are not in the survey {survey.image_dir}: "
            "batch the survey's own image names"
        )
    x.m0_dir.mkdir(parents=True, exist_ok=True)
    x.depth_dir.mkdir(parents=True, exist_ok=True)
    index = InputIndex(run.priors_dir / "index.json")
    old_calib = (
        {c["image"]: c for c in json.loads(x.calib_path.read_text()).get("views", [])}
        if x.calib_path.is_file()
        else {}
    )
    out_batch = M0DepthBatch(
        run_dir=str(run.root),
        names=[r.name for r in records],
        segmenter=x.segmenter.name,
        depth_source=x.depth_name,
        ground_plane=getattr(building, "ground_plane", None),
    )
    calib, computed, sparse = out_batch.calibrations, out_batch.computed, x.sparse
    gate_start = list(getattr(x.segmenter, "gate_counts", [0, 0]))
    for rec in records:
        name = rec.name
        cam = sparse.cameras.get(name)
        if cam is None:
            out_batch.unregistered.append(name)
            continue
        cam = working_camera(cam, cfg.max_long_side)
        out_batch.cameras[name] = cam.to_json()
        stem = Path(name).stem
        cam_key = input_hash(cam.to_json(), x.sfm_hash)
        img = None
        # M0
        out = x.m0_dir / f"{stem}.png"
        h = input_hash(x.seg_key, rec.sha256, cam_key)
        if not index.fresh(f"M0/{stem}", h, out):
            img = load_image(survey, name, cam)
            write_mask(out, _on_grid(x.segmenter.segment(img, name), cam))
            index.set(f"M0/{stem}", h)
            computed["M0"] += 1
        out_batch.add_file(f"M0/{stem}", out)
        # depth
        out = x.depth_dir / f"{stem}.npy"
        dense_map = x.dense_depth_dir / f"{stem}.npy"
        h = input_hash(x.depth_key, rec.sha256, cam_key, file_hash(dense_map) if x.dkind == "dense" else "")
        prev = old_calib.get(name)
        if index.fresh(f"depth/{stem}", h) and prev is not None and (out.is_file() or not prev["ok"]):
            calib.append(ViewCalibration.model_validate(prev))
            if out.is_file():
                out_batch.add_file(f"depth/{stem}", out)
            continue
        if x.dkind == "onnx" and img is None:
            img = load_image(survey, name, cam)
        c, inv = _calibrated_depth(x, name, cam, dense_map, img)
        if inv is not None:
            with atomic_file(out) as tmp, open(tmp, "wb") as fh:
                np.save(fh, inv)
            out_batch.add_file(f"depth/{stem}", out)
        elif out.is_file():
            out.unlink()
        calib.append(c)
        index.set(f"depth/{stem}", h)
        computed["depth"] += 1
    out_batch.m0_gate = getattr(x.segmenter, "gate_name", None)
    gate_end = getattr(x.segmenter, "gate_counts", [0, 0])
    out_batch.gate_counts = [int(gate_end[k] - gate_start[k]) for k in range(2)]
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
    write_json_atomic(
        calib_path,
        {
            "depth_source": depth_name,
            "applied_affine": depth_name != "dense_depth_maps",
            "views": [c.model_dump(mode="json") for c in calib],
            "dropped": dropped,
        },
    )
    art = PriorsArtifact(
        run_dir=str(run.root),
        segmenter=segmenter,
        depth_source=depth_name,
        mask_dirs={"M0": str(m0_dir.relative_to(run.root))},
        depth_dir=str(depth_dir.relative_to(run.root)),
        dropped_depth_views=dropped,
    )
    art.add_file("calibration", calib_path)
    cameras_path = run.priors_dir / "cameras.json"  # what the masks and depth maps are stored for
    write_json_atomic(cameras_path, {"views": {n: c for b in batches for n, c in sorted(b.cameras.items())}})
    art.add_file("cameras", cameras_path)
    ok = [c for c in calib if c.ok]
    art.summary = {
        "n_views": len(calib),
        "n_depth_ok": len(ok),
        "n_depth_dropped": len(dropped),
        "computed": computed,
        "unregistered": unregistered,
        "median_calibration_residual": float(np.median([c.residual for c in ok])) if ok else None,
        "masks_sha256": {"M0": sha256_tree(m0_dir, "*.png")},
        "depth_sha256": sha256_tree(depth_dir, "*.npy"),
        "ground_plane": next((b.ground_plane for b in batches if b.ground_plane is not None), None),
        "m0_gate": batches[0].m0_gate,
        # the share of the surface model's pixels the gate vetoed, over the masks computed in this run
        "m0_gate_vetoed": (
            round(sum(b.gate_counts[1] for b in batches) / max(sum(b.gate_counts[0] for b in batches), 1), 4)
            if batches[0].m0_gate
            else None
        ),
    }
    art.wall_s = wall_s
    run.note(
        priors={"segmenter": art.segmenter, "m0_gate": batches[0].m0_gate, "depth_source": art.depth_source}
    )
    return art


def run_m0_and_depth(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    dense: DenseCloudArtifact | None,
    building: BuildingCloudArtifact | None,
    cfg: PriorsConfig,
    run: RunFolder,
    segmenter: BackgroundSegmenter | None = None,
    *,
    depth_model: OnnxDepthModel | None = None,
) -> PriorsArtifact:
    """M0 for every registered image, and calibrated inverse depth; cached per image.

    One batch of the whole survey; the flow maps ``m0_depth_batch`` over batches instead (the same
    files and artifact). Stage records in run.json belong to the orchestrator (the flow, a benchmark)."""
    t0 = time.perf_counter()
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    batch = m0_depth_batch(survey, recon, dense, building, cfg, run, None, segmenter, depth_model=depth_model)
    return merge_m0_depth([batch], run, wall_s=time.perf_counter() - t0)
