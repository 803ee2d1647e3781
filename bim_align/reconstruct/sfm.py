"""Structure from motion with COLMAP (pycolmap): camera poses and a sparse cloud (paper 2.2).

``run_sfm`` feeds COLMAP exactly the images the survey scan accepted (corrupt files never reach
it), matches exhaustively for small surveys and sequentially for large ones, maps incrementally
(or globally), keeps the largest model and writes it to ``OUT/sfm/`` (``atomic_dir``: only its own
files are replaced, only after success), so a failed run leaves a previous good model in place.
The database and mapper scratch live under ``run.work_dir / "sfm"``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from bim_align.artifacts import ReconstructionArtifact, SurveyArtifact
from bim_align.errors import InputError, StageError
from bim_align.reconstruct.config import SfmConfig
from bim_align.run_folder import RunFolder, atomic_dir, scratch_dir

MIN_IMAGES = 3
"""Fewer usable photos cannot give a reconstruction worth aligning to (two views fix no scale chain)."""
SFM_SCRATCH = ("database.db", "database.db-journal", "database.db-wal", "database.db-shm", "models")
"""What SfM writes into ``work/sfm/`` (cleared before each run; other files there are left alone)."""


def _prior_camera_params(survey: SurveyArtifact, cfg: SfmConfig) -> str:
    """COLMAP camera parameter string from the EXIF focal length, or '' when there is no usable prior.

    Giving COLMAP explicit parameters marks the focal length as a trusted prior (it is still refined
    by bundle adjustment). Only used when every image with a focal length has the same size, since
    one parameter string applies to all images.
    """
    import pycolmap

    with_focal = [r for r in survey.images if r.focal_px]
    if not with_focal:
        return ""
    sizes = {(r.width, r.height) for r in survey.images}
    if len(sizes) != 1:
        return ""
    w, h = sizes.pop()
    focal = float(np.median([r.focal_px for r in with_focal]))
    cam = pycolmap.Camera.create_from_model_name(1, cfg.camera_model, focal, w, h)
    return cam.params_to_string()


def _match(db: Path, n_images: int, cfg: SfmConfig) -> str:
    """Run the matcher chosen by ``cfg.matcher``; return its name."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions(num_threads=cfg.num_threads)
    kind = cfg.matcher
    if kind == "auto":
        kind = "exhaustive" if n_images <= cfg.exhaustive_max_images else "sequential"
    if kind == "exhaustive":
        pycolmap.match_exhaustive(str(db), matching_options=matching, device=pycolmap.Device.cpu)
    elif kind == "sequential":
        # Loop detection needs a vocabulary tree file; without one, sequential overlap alone.
        vocab = cfg.vocab_tree_path
        pairing = pycolmap.SequentialPairingOptions(
            overlap=cfg.sequential_overlap, loop_detection=bool(vocab), num_threads=cfg.num_threads)
        if vocab:
            pairing.vocab_tree_path = vocab
        pycolmap.match_sequential(str(db), matching_options=matching, pairing_options=pairing,
                                  device=pycolmap.Device.cpu)
    elif kind == "vocabtree":
        if not cfg.vocab_tree_path or not Path(cfg.vocab_tree_path).is_file():
            raise InputError(f"sfm.matcher='vocabtree' needs sfm.vocab_tree_path to name a COLMAP vocabulary "
                             f"tree file (got {cfg.vocab_tree_path!r}); download one or use matcher='sequential'")
        pairing = pycolmap.VocabTreePairingOptions(vocab_tree_path=cfg.vocab_tree_path,
                                                   num_threads=cfg.num_threads)
        pycolmap.match_vocabtree(str(db), matching_options=matching, pairing_options=pairing,
                                 device=pycolmap.Device.cpu)
    else:  # pragma: no cover - the config Literal forbids it
        raise InputError(f"unknown sfm.matcher {cfg.matcher!r}")
    return kind


def _map(db: Path, image_dir: Path, out: Path, cfg: SfmConfig) -> dict[int, Any]:
    import pycolmap

    out.mkdir(parents=True, exist_ok=True)
    if cfg.mapper == "global":
        opts = pycolmap.GlobalPipelineOptions(num_threads=cfg.num_threads, random_seed=cfg.random_seed)
        return pycolmap.global_mapping(str(db), str(image_dir), str(out), options=opts)
    opts = pycolmap.IncrementalPipelineOptions(num_threads=cfg.num_threads, random_seed=cfg.random_seed)
    opts.ba_refine_principal_point = cfg.refine_principal_point
    return pycolmap.incremental_mapping(str(db), str(image_dir), str(out), options=opts)


def sfm_summary(rec: Any) -> dict[str, float]:
    return {
        "registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
    }


def run_sfm(survey: SurveyArtifact, cfg: SfmConfig, run: RunFolder) -> ReconstructionArtifact:
    """SIFT + matching + mapping on the survey's usable images; writes ``OUT/sfm/``.

    Raises ``InputError`` for fewer than 3 usable images and ``StageError`` when COLMAP registers
    nothing or fewer than ``cfg.min_registered_fraction`` of the images.
    """
    import pycolmap

    t0 = time.perf_counter()
    names = [r.name for r in survey.images]
    image_dir = Path(survey.image_dir)
    if len(names) < MIN_IMAGES:
        raise InputError(f"survey {image_dir} has {len(names)} usable image(s); SfM needs at least {MIN_IMAGES}")
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise InputError(f"survey {image_dir} lists images that are not in the folder: {missing[:5]}; rescan it")

    reader = pycolmap.ImageReaderOptions(camera_model=cfg.camera_model)
    prior = _prior_camera_params(survey, cfg)
    if prior:
        reader.camera_params = prior
    extraction = pycolmap.FeatureExtractionOptions(num_threads=cfg.num_threads, max_image_size=cfg.max_image_size)
    extraction.sift.max_num_features = cfg.max_num_features
    mode = pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.PER_IMAGE
    times: dict[str, float] = {}
    # A stale database would mix in another run's images: the scratch starts without our old entries
    # (anything else in work/sfm/ is someone's and stays).
    with scratch_dir(run.work_dir / "sfm", SFM_SCRATCH) as work:
        db = work / "database.db"
        t = time.perf_counter()
        pycolmap.extract_features(str(db), str(image_dir), image_names=names, camera_mode=mode,
                                  reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
        times["extract_s"] = time.perf_counter() - t
        t = time.perf_counter()
        matcher = _match(db, len(names), cfg)
        times["match_s"] = time.perf_counter() - t
        t = time.perf_counter()
        recs = _map(db, image_dir, work / "models", cfg)
        times["map_s"] = time.perf_counter() - t

    if not recs:
        raise StageError(f"SfM registered no image of survey {image_dir} ({len(names)} images): the photos share "
                         "too few features; check overlap (10-15 degrees between views) and texture")
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    stats = sfm_summary(rec)
    registered_names = {img.name for img in rec.images.values() if img.has_pose}
    unregistered = [n for n in names if n not in registered_names]
    fraction = stats["registered"] / len(names)
    if fraction < cfg.min_registered_fraction:
        raise StageError(
            f"SfM registered {stats['registered']} of {len(names)} images of survey {image_dir} "
            f"({fraction:.0%} < min_registered_fraction {cfg.min_registered_fraction:.0%}); "
            f"unregistered: {unregistered[:10]}. Add overlapping photos or check the survey")

    with atomic_dir(run.sfm_dir) as tmp:
        rec.write_binary(str(tmp))
    art = ReconstructionArtifact(run_dir=str(run.root), registered=stats["registered"], total=len(names),
                                 points=stats["points"],
                                 mean_reprojection_error_px=stats["mean_reprojection_error_px"],
                                 mean_track_length=stats["mean_track_length"], unregistered=unregistered)
    for key in ("cameras", "images", "points3D"):
        art.add_file(key, run.sfm_dir / f"{key}.bin")
    art.summary = {**stats, "total": len(names), "matcher": matcher, "mapper": cfg.mapper,
                   "models": len(recs), "focal_prior": bool(prior), **{k: round(v, 3) for k, v in times.items()}}
    art.wall_s = time.perf_counter() - t0
    return art
