"""Quality of a reconstruction against ground truth (tests, benchmarks, synthetic surveys).

The SfM frame differs from the ground-truth frame by an unknown similarity; it is fitted from the
cameras, centres AND orientations (centres alone are unreliable on shallow arcs), by
``bim_align.geometry.fit_sim3_cameras`` (the one camera fit, re-exported by ``align.sim3``). Cloud accuracy
and completeness are measured against a ground-truth mesh mapped into the SfM frame.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bim_align.cameras import Camera
from bim_align.geometry import fit_sim3_cameras, transform_points


def camera_center_errors(
    sfm: Mapping[str, Camera], gt: Mapping[str, Camera]
) -> tuple[np.ndarray, dict[str, float]]:
    """Fit SfM -> GT from cameras; return (T_sfm_to_gt, name -> centre error in GT units)."""
    T = fit_sim3_cameras(sfm, gt)
    errs = {}
    for n in sorted(set(sfm) & set(gt)):
        errs[n] = float(np.linalg.norm(transform_points(T, sfm[n].center) - gt[n].center))
    return T, errs


def points_to_mesh_distance(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unsigned distance of each point to a triangle mesh (open3d RaycastingScene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(triangles, np.uint32))
    )
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)
