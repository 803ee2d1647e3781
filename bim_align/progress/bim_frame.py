"""The as-built survey in the BIM's own frame and units: ``OUT/bim_frame/``.

  asbuilt.laz    the dense cloud (LAS 1.2, point format 3: RGB) with ASPRS classes 6 building
                 (the points the building stage kept), 2 ground (on or below its ground plane),
                 1 the rest; coordinates in BIM units at ``las_resolution_cm``
  asbuilt.ply    the same points and colours (float64 PLY)
  building.ply   the extracted building cloud
  sfm/           the COLMAP model (cameras.bin images.bin points3D.bin) moved by sfm_to_bim
  transform.json {"sfm_to_bim", "bim_to_sfm", "units", "alpha_cm_per_bim_unit"}

A BIM far from its origin (site coordinates in mm) keeps full precision: PLY holds doubles and the
LAS header's offset takes the large part of every coordinate.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bim_align.align import sim3
from bim_align.errors import InputError

LAS_UNCLASSIFIED, LAS_GROUND, LAS_BUILDING = 1, 2, 6


def classify_points(
    dense: np.ndarray,
    building: np.ndarray,
    building_radius: float,
    ground_plane: list[float] | None,
    ground_distance: float,
) -> np.ndarray:
    """[N] uint8 ASPRS classes of the dense points (all in one frame).

    A dense point is building when a point of the building cloud lies within ``building_radius``
    (that cloud was voxel-thinned and smoothed, so it is no subset of the dense cloud); ground
    when it lies on or below the ground plane (normal towards the cameras) within ``ground_distance``.
    """
    from scipy.spatial import cKDTree

    cls = np.full(len(dense), LAS_UNCLASSIFIED, dtype=np.uint8)
    if ground_plane is not None:
        g = np.asarray(ground_plane, dtype=np.float64)
        cls[dense @ g[:3] + g[3] <= ground_distance] = LAS_GROUND
    if len(building) and len(dense):
        d, _ = cKDTree(building).query(dense, k=1, distance_upper_bound=building_radius)
        cls[np.isfinite(d)] = LAS_BUILDING
    return cls


def write_las(
    path: str | Path, points: np.ndarray, colors: np.ndarray, classification: np.ndarray, resolution: float
) -> None:
    """LAS/LAZ (by suffix) with integer coordinates at ``resolution`` (same unit as ``points``)."""
    import laspy

    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(P) == 0:
        raise InputError("the as-built cloud is empty: nothing to write to LAS (re-run the dense stage)")
    lo, hi = P.min(0), P.max(0)
    # LAS coordinates are int32 steps from the offset: coarsen the step if the extent needs it.
    scale = max(float(resolution), float((hi - lo).max()) / 2.0e9)
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.offsets = np.floor(lo / scale) * scale
    header.scales = np.full(3, scale)
    las = laspy.LasData(header)
    las.x, las.y, las.z = P[:, 0], P[:, 1], P[:, 2]
    c16 = np.asarray(colors, dtype=np.uint16) * 257  # 8-bit -> LAS's 16-bit colour
    las.red, las.green, las.blue = c16[:, 0], c16[:, 1], c16[:, 2]
    las.classification = np.asarray(classification, dtype=np.uint8)
    las.write(str(path))


def read_las(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points [N,3] float64, classification [N]) of a LAS/LAZ file."""
    import laspy

    las = laspy.read(str(path))
    return np.stack([las.x, las.y, las.z], axis=1).astype(np.float64), np.asarray(las.classification)


def write_colmap_in_frame(sfm_dir: str | Path, out_dir: str | Path, new_from_sfm: np.ndarray) -> int:
    """Write the COLMAP model of ``sfm_dir`` moved by the similarity into ``out_dir``; returns its image count."""
    import pycolmap

    sfm_dir, out_dir = Path(sfm_dir), Path(out_dir)
    if not (sfm_dir / "images.bin").is_file() and not (sfm_dir / "images.txt").is_file():
        raise InputError(f"{sfm_dir} holds no COLMAP model (images.bin missing): run the SfM stage first")
    rec = pycolmap.Reconstruction(str(sfm_dir))
    s, R, t = sim3.decompose_sim3(new_from_sfm)
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(out_dir))
    return len(rec.images)
