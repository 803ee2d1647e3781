"""Alignment accuracy: the paper's 2D and 3D reprojection RMSE per stage, plus the manual baseline.

For every BIM -> SfM similarity ``T`` (each stage of ``alignment.json``, the manual baseline, the
oracle when the run has ground truth) and every annotated image:

* 2D: the annotated BIM point is mapped by ``T`` and projected with that image's SfM camera,
  through its lens model (the annotated pixels are raw-photo pixels; ``Camera.project_photo``);
  the error is its pixel distance to the annotated pixel.
* 3D: the annotated pixel's ray (``Camera.rays_photo``, lens model too) is cast onto the aligned BIM (``T`` applied to the mesh), the hit
  is mapped back to BIM coordinates by ``T^-1`` and its distance to the annotated BIM point,
  times alpha, is the error in cm. Casting the ray mapped by ``T^-1`` onto the BIM in its own frame
  gives the same hit (a similarity preserves incidence), so one ray-casting scene serves every
  stage; the mesh is shifted to its centroid first because open3d casts in float32.

Per image: RMSE over its points; then mean, median and p95 over images. Unregistered annotated
images, points behind the camera (or outside the lens model's field) and ray misses are counted in the result, never silently dropped
from the counts (they cannot contribute an error, so they are excluded from the RMSEs).

Frames: the ``asbuilt`` points of the manual ``pairs`` may live in another frame than the run's SfM
frame (a synthetic survey writes them in its world frame). ``bim_align.io.correspondences``
documents the optional ``asbuilt_frame`` field; with ``{"cameras": PATH}`` (or a synthetic
``cameras.json`` beside the file) ``SfM <- frame`` is fitted by ``fit_sim3_cameras`` from those
cameras to the run's SfM cameras (centres and orientations). When a ``site.json`` with
``bim_to_world`` lies beside the file too, the ``oracle`` row is ``(SfM <- world) bim_to_world``:
the best any alignment can do given the SfM cameras, i.e. the SfM floor.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bim_align.align import sim3
from bim_align.align.alignment_file import final_matrix, read_alignment, stage_matrices
from bim_align.artifacts import MetricsArtifact, StageMetrics
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.io.correspondences import (
    Correspondence,
    Correspondences,
    load_cameras_json,
    load_correspondences,
)
from bim_align.run_folder import RunFolder


class MeshRaycaster:
    """Ray casting on a triangle mesh in its own frame (open3d), shifted to its centroid for float32."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        V = np.asarray(vertices, dtype=np.float64)
        if len(V) == 0 or len(faces) == 0:
            raise InputError("the BIM mesh has no faces; the 3D metric needs the BIM surface")
        self.shift = V.mean(0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor((V - self.shift).astype(np.float32)),
            o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)),
        )

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """First hits [N,3] (NaN where the ray misses)."""
        import open3d as o3d

        if len(origins) == 0:
            return np.zeros((0, 3))
        d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        rays = np.concatenate([origins - self.shift, d], axis=1).astype(np.float32)
        t = self.scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        hit = origins + t[:, None] * d
        hit[~np.isfinite(t)] = np.nan
        return hit


def _stats(values: Sequence[float]) -> dict[str, float]:
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return {}
    return {
        "mean": float(v.mean()),
        "median": float(np.median(v)),
        "p95": float(np.percentile(v, 95)),
        "n_images": len(v),
    }


def stage_metrics(
    T_bim_to_sfm: np.ndarray,
    cameras: Mapping[str, Camera],
    correspondences: Sequence[Correspondence],
    raycaster: MeshRaycaster | None,
    alpha_cm_per_bim_unit: float,
) -> StageMetrics:
    """2D (px) and 3D (cm) per-image RMSE of one BIM -> SfM similarity, with mean/median/p95 over images."""
    T = np.asarray(T_bim_to_sfm, dtype=np.float64)
    T_inv = sim3.invert_sim3(T)
    _, R_inv, _ = sim3.decompose_sim3(T_inv)
    by_image: dict[str, list[Correspondence]] = {}
    for c in correspondences:
        by_image.setdefault(c.image, []).append(c)
    per_px: dict[str, float] = {}
    per_cm: dict[str, float] = {}
    unregistered, behind, misses, n_points = [], 0, 0, 0
    for name, cs in sorted(by_image.items()):
        cam = cameras.get(name)
        if cam is None:
            unregistered.append(name)
            continue
        Xb = np.array([c.bim for c in cs], dtype=np.float64)
        px = np.array([c.pixel for c in cs], dtype=np.float64)
        n_points += len(cs)
        # correspondences are raw-photo pixels: project and cast through the SfM lens model
        uv, _ = cam.project_photo(sim3.apply(T, Xb))
        front = np.all(np.isfinite(uv), axis=1)
        behind += int((~front).sum())
        if front.any():
            per_px[name] = float(np.sqrt(np.mean(np.sum((uv[front] - px[front]) ** 2, axis=1))))
        if raycaster is not None:
            o, d = cam.rays_photo(px)
            hit = raycaster.cast(sim3.apply(T_inv, o), d @ R_inv.T)
            ok = np.all(np.isfinite(hit), axis=1)
            misses += int((~ok).sum())
            if ok.any():
                err = np.linalg.norm(hit[ok] - Xb[ok], axis=1) * alpha_cm_per_bim_unit
                per_cm[name] = float(np.sqrt(np.mean(err**2)))
    return StageMetrics(
        rmse_px=_stats(per_px.values()),
        rmse_cm=_stats(per_cm.values()),
        per_image_px=per_px,
        per_image_cm=per_cm,
        n_points=n_points,
        n_unregistered=len(unregistered),
        n_ray_misses=misses,
        n_behind_camera=behind,
        unregistered_images=unregistered,
        n_images=len(by_image),
        bim_to_sfm=T.tolist(),
    )


def manual_baseline(corr: Correspondences, sfm_from_frame: np.ndarray) -> np.ndarray:
    """Umeyama similarity from the ``pairs`` (BIM -> as-built, mapped into the SfM frame)."""
    if len(corr.pairs) < 3:
        raise InputError(
            f"{corr.source}: {len(corr.pairs)} BIM/as-built pairs; the manual baseline needs 3 or more"
        )
    B = np.array([p.bim for p in corr.pairs], dtype=np.float64)
    A = sim3.apply(sfm_from_frame, np.array([p.asbuilt for p in corr.pairs], dtype=np.float64))
    return sim3.umeyama(B, A, with_scale=True)


@dataclass
class FrameInfo:
    sfm_from_frame: np.ndarray
    source: str
    """'sfm' (pairs already in the SfM frame), 'given' or 'cameras:<path>'."""
    oracle: np.ndarray | None = None
    n_cameras: int = 0


def resolve_frame(corr: Correspondences, sfm_cameras: Mapping[str, Camera]) -> FrameInfo:
    """SfM <- (the pairs' frame), and the oracle BIM -> SfM when ground truth lies beside the file."""
    if corr.asbuilt_frame is not None and corr.asbuilt_frame.sfm_from_frame is not None:
        info = FrameInfo(np.asarray(corr.asbuilt_frame.sfm_from_frame, dtype=np.float64), "given")
    else:
        cams_path = corr.cameras_path()
        if cams_path is None:
            info = FrameInfo(np.eye(4), "sfm")
        else:
            gt = load_cameras_json(cams_path)
            common = set(gt) & set(sfm_cameras)
            if len(common) < 3:
                raise InputError(
                    f"{cams_path}: only {len(common)} of its cameras are registered in the run; "
                    "cannot relate its frame to the SfM frame"
                )
            info = FrameInfo(
                sim3.fit_sim3_cameras(gt, sfm_cameras), f"cameras:{cams_path}", n_cameras=len(common)
            )
    site = Path(corr.source).parent / "site.json" if corr.source else None
    if site is not None and site.is_file():
        d = json.loads(site.read_text())
        if "bim_to_world" in d and info.source != "sfm":
            info.oracle = info.sfm_from_frame @ np.asarray(d["bim_to_world"], dtype=np.float64)
    return info


def _read_bim_mesh(run: RunFolder) -> tuple[np.ndarray, np.ndarray]:
    from bim_align.io.bim import load_mesh_npz, run_bim_mesh_path

    m = load_mesh_npz(run_bim_mesh_path(run.root))  # the float64 BIM; an InputError names the missing file
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces)


def evaluate(
    cameras: Mapping[str, Camera],
    corr: Correspondences,
    stages: Mapping[str, np.ndarray],
    vertices: np.ndarray | None,
    faces: np.ndarray | None,
    frame: FrameInfo | None = None,
) -> tuple[dict[str, StageMetrics], FrameInfo]:
    """Metrics of every given stage, plus 'manual' (when pairs exist) and 'oracle' (when known). Pure."""
    frame = frame or resolve_frame(corr, cameras)
    ray = MeshRaycaster(vertices, faces) if vertices is not None and faces is not None else None
    all_T = dict(stages)
    if corr.pairs:
        all_T["manual"] = manual_baseline(corr, frame.sfm_from_frame)
    if frame.oracle is not None:
        all_T["oracle"] = frame.oracle
    out = {
        name: stage_metrics(T, cameras, corr.correspondences, ray, corr.alpha_cm_per_bim_unit)
        for name, T in all_T.items()
    }
    return out, frame


def evaluate_run(run_dir: str | Path, correspondences_path: str | Path) -> MetricsArtifact:
    """Stage: ``metrics.json`` for every stage in ``alignment.json`` plus the manual and oracle rows."""
    from bim_align.io.colmap import read_sparse_model

    t0 = time.perf_counter()
    run = RunFolder(run_dir)
    corr = load_correspondences(correspondences_path)
    doc = read_alignment(run)
    if doc is None:
        raise InputError(
            f"{run.alignment_json} is missing or unreadable; run the alignment before evaluating"
        )
    stages = stage_matrices(doc)
    final = final_matrix(doc)
    if not stages and final is not None:
        stages = {"final": final}
    model = read_sparse_model(run.sfm_dir)
    V, F = _read_bim_mesh(run)
    results, frame = evaluate(model.cameras, corr, stages, V, F)
    alpha_run = (doc.get("units") or {}).get("alpha_cm_per_bim_unit")
    notes = []
    if alpha_run is not None and abs(alpha_run / corr.alpha_cm_per_bim_unit - 1) > 1e-6:
        notes.append(
            f"alpha differs: run {alpha_run}, correspondences {corr.alpha_cm_per_bim_unit} (the latter is used)"
        )
    out = {
        "correspondences": str(Path(correspondences_path).resolve()),
        "alpha_cm_per_bim_unit": corr.alpha_cm_per_bim_unit,
        "asbuilt_frame": {
            "source": frame.source,
            "sfm_from_frame": frame.sfm_from_frame.tolist(),
            "n_cameras": frame.n_cameras,
        },
        "stages": {k: v.model_dump() for k, v in results.items()},
        "notes": notes,
    }
    run.write_json(run.metrics_json, out)  # stamped with the run that computed it
    art = MetricsArtifact(run_dir=str(run.root), stages=results)
    art.add_file("metrics", run.metrics_json)
    art.summary = {
        k: {"px_mean": v.rmse_px.get("mean"), "cm_mean": v.rmse_cm.get("mean")} for k, v in results.items()
    }
    art.summary["asbuilt_frame"] = frame.source
    art.wall_s = time.perf_counter() - t0
    return art


__all__ = [
    "FrameInfo",
    "MeshRaycaster",
    "evaluate",
    "evaluate_run",
    "manual_baseline",
    "resolve_frame",
    "stage_metrics",
]
