"""The building stage with the photos' vote: building points a segmentation model calls not building are dropped.

The geometric extraction (``reconstruct.building``) keeps whatever stands over the building's
footprint as densely as a wall. A scaffold's boarded lifts, toe boards and rails do (issue 14): on the
tuning scaffold sites (zoo 7, 19, 31, 43) 2-10 % of the kept points were scaffold, 0.4-2 m in front of
the facade, and they stretched the initial alignment's scale by up to 7 % (with them taken out by the
truth labels: zoo 7 +3.6 % -> +0.1 %, zoo 19 +7.0 % -> +2.9 %).

So each building point is projected into every registered view whose dense depth map agrees with the
point's depth there (the view sees it, not something in front of it), and the model's building
probability at that pixel votes. A point seen by at least ``building.semantic_min_views`` views is
kept when at least ``building.semantic_min_share`` of them call it building; points fewer views see
are kept (no evidence). On the held-out tuning scaffold site zoo 7 the shipped model's vote (it was
trained on zoo seeds 12-71) rejects 95 % of the scaffold points and 6 % of the building's.

This module composes the two layers (``reconstruct`` cannot import ``priors``); the maths of each
stays in its own layer. It is the ``building`` stage's target in ``pipeline.STAGES``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bim_align.artifacts import (
    BuildingCloudArtifact,
    DenseCloudArtifact,
    ReconstructionArtifact,
    SurveyArtifact,
)
from bim_align.cameras import Camera
from bim_align.io.colmap import read_sparse_model
from bim_align.priors.config import PriorsConfig
from bim_align.priors.inputs import load_image, sfm_dir, working_camera
from bim_align.priors.segmentation import OnnxSemanticSegmenter, gate_segmenter, project_to_pixels
from bim_align.reconstruct import building as geometric
from bim_align.reconstruct.config import BuildingConfig
from bim_align.reconstruct.dense import read_depth_map
from bim_align.run_folder import RunFolder


def point_votes(
    points: np.ndarray,
    views: list[tuple[Camera, np.ndarray | None, np.ndarray]],
    tolerance: float,
) -> tuple[np.ndarray, np.ndarray]:
    """(views that see each point [M], of them those that call it building [M]).

    ``views`` are (camera at the working size, its dense z-depth at that size or None, the model's
    building call [H,W] bool at that size). A view sees a point when the point is in front of the
    camera, inside the image and the dense depth at its pixel is within ``tolerance`` of its depth;
    a view without a depth map sees nothing (no evidence which surface its pixel shows)."""
    n = len(points)
    seen = np.zeros(n, np.int32)
    building = np.zeros(n, np.int32)
    for cam, depth, call in views:
        if depth is None:
            continue
        x, y, z, idx = project_to_pixels(cam, points, with_index=True)
        d = depth[y, x]
        idx = idx[(d > 0) & (np.abs(d - z) <= tolerance)]
        if not len(idx):
            continue
        # The photo's own pixel (lens distortion kept) for the model's call.
        uvp, _ = cam.project_photo(points[idx])
        xp = np.clip(np.floor(uvp[:, 0]).astype(np.int64), 0, call.shape[1] - 1)
        yp = np.clip(np.floor(uvp[:, 1]).astype(np.int64), 0, call.shape[0] - 1)
        seen[idx] += 1
        building[idx] += call[yp, xp]
    return seen, building


def vote_keep(seen: np.ndarray, building: np.ndarray, cfg: BuildingConfig) -> np.ndarray:
    """Points kept: seen by fewer than ``semantic_min_views`` views, or called building by at least
    ``semantic_min_share`` of those that see them."""
    return (seen < cfg.semantic_min_views) | (building >= cfg.semantic_min_share * seen)


def photo_vote(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    depth_dir: Path,
    model: OnnxSemanticSegmenter,
    cfg: BuildingConfig,
) -> geometric.PointFilter:
    """The filter ``reconstruct.building`` applies to its building points: the model's multi-view vote."""

    def run(points: np.ndarray, spacing: float) -> tuple[np.ndarray, dict]:
        t0 = time.perf_counter()
        cams = read_sparse_model(sfm_dir(recon)).cameras
        views = []
        for rec in survey.images:
            sfm_cam = cams.get(rec.name)
            if sfm_cam is None:
                continue
            cam = working_camera(sfm_cam, cfg.semantic_max_long_side)
            dpath = depth_dir / f"{Path(rec.name).stem}.npy"
            depth = read_depth_map(dpath, cam.pinhole()) if dpath.is_file() else None
            call = model.background_margin(load_image(survey, rec.name, cam)) <= 0.0
            views.append((cam, depth, call))
        seen, building = point_votes(points, views, cfg.semantic_depth_factor * spacing)
        keep = vote_keep(seen, building, cfg)
        voted = seen >= cfg.semantic_min_views
        return keep, {
            "model": Path(model.model_path).name,
            "views": len(views),
            "views_with_depth": sum(v[1] is not None for v in views),
            "points": len(points),
            "points_voted": int(voted.sum()),
            "dropped": int((~keep).sum()),
            "dropped_fraction": round(float((~keep).mean()), 4),
            "wall_s": round(time.perf_counter() - t0, 2),
        }

    return run


def check_building_model(cfg: BuildingConfig) -> dict[str, str]:
    """``InputError`` naming the file unless ``building.semantic_model`` is usable (the preflight calls it before
    SfM: a bad path would otherwise fail only after the dense stage). Returns {role: resolved path} checked."""
    from bim_align.priors.model_choice import check_semantic
    from bim_align.priors.surface import gate_files

    files = gate_files(cfg.semantic_model, "building.semantic_model")
    if files is None:
        return {}
    check_semantic(*files, [*VOTE_PRIORS.background_classes, "not building"])
    return {"building_semantic_model": str(files[0].resolve())}


VOTE_PRIORS = PriorsConfig()
"""The vote model's input normalisation and background classes: the priors' defaults (the shipped model was
trained with them); its input size comes from its own signature."""


def extract_building(
    dense: DenseCloudArtifact,
    recon: ReconstructionArtifact,
    cfg: BuildingConfig,
    run: RunFolder,
    survey: SurveyArtifact | None = None,
) -> BuildingCloudArtifact:
    """The building stage: ``reconstruct.building.extract_building`` with the photos' vote when
    ``cfg.semantic_model`` is set and the survey's photos are given."""
    point_filter: geometric.PointFilter | None = None
    if cfg.semantic_model is not None and survey is not None:
        model = gate_segmenter(cfg.semantic_model, VOTE_PRIORS, "building.semantic_model")
        if model is not None:
            depth_dir = run.root / (dense.depth_dir or "dense/depth")
            point_filter = photo_vote(survey, recon, depth_dir, model, cfg)
    return geometric.extract_building(dense, recon, cfg, run, point_filter=point_filter)
