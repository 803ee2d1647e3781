"""Read a COLMAP model (``OUT/sfm/``) into plain numpy cameras and points."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError


@dataclass
class SparseModel:
    cameras: dict[str, Camera]
    """Registered images by name."""
    points: np.ndarray
    """[P,3] sparse points (world = SfM frame)."""
    colors: np.ndarray
    """[P,3] uint8."""
    errors: np.ndarray
    """[P] reprojection error per point in px."""
    visibility: dict[str, np.ndarray]
    """Image name -> indices into ``points`` observed in that image."""
    observations: dict[str, np.ndarray]
    """Image name -> [M,2] pixel of each observed point (same order as ``visibility``)."""


def camera_from_pycolmap(image, camera) -> Camera:
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    T = np.eye(4)
    T[:3, :] = np.asarray(image.cam_from_world().matrix(), dtype=np.float64)
    return Camera(
        image.name,
        K,
        T,
        int(camera.width),
        int(camera.height),
        str(camera.model_name),
        [float(p) for p in camera.params],
    )


def read_sparse_model(sfm_dir: str | Path) -> SparseModel:
    import pycolmap

    sfm_dir = Path(sfm_dir)
    if not (sfm_dir / "images.bin").is_file() and not (sfm_dir / "images.txt").is_file():
        raise InputError(f"{sfm_dir} holds no COLMAP model (images.bin missing)")
    rec = pycolmap.Reconstruction(str(sfm_dir))
    cams: dict[str, Camera] = {}
    for img in rec.images.values():
        if img.has_pose:
            cams[img.name] = camera_from_pycolmap(img, rec.cameras[img.camera_id])
    ids = sorted(rec.points3D.keys())
    index = {pid: i for i, pid in enumerate(ids)}
    pts = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    cols = np.array([rec.points3D[i].color for i in ids], dtype=np.uint8).reshape(-1, 3)
    errs = np.array([rec.points3D[i].error for i in ids], dtype=np.float64)
    vis: dict[str, np.ndarray] = {}
    obs: dict[str, np.ndarray] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        idx, uv = [], []
        for p2 in img.points2D:
            if p2.has_point3D():
                idx.append(index[p2.point3D_id])
                uv.append(p2.xy)
        vis[img.name] = np.asarray(idx, dtype=np.int64)
        obs[img.name] = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    return SparseModel(cams, pts, cols, errs, vis, obs)
