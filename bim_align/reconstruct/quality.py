"""Quality of a reconstruction against ground truth (tests, benchmarks, synthetic surveys).

The SfM frame differs from the ground-truth frame by an unknown similarity; it is fitted from the
cameras, centres AND orientations (centres alone are unreliable on shallow arcs). Cloud accuracy
and completeness are measured against a ground-truth mesh mapped into the SfM frame.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from bim_align.cameras import Camera
from bim_align.geometry import transform_points, umeyama


def fit_sim3_cameras(src: Mapping[str, Camera], dst: Mapping[str, Camera]) -> np.ndarray:
    """Similarity mapping the ``src`` frame onto the ``dst`` frame from shared cameras.

    Each camera contributes its centre and three points one scene-length along its axes, so the
    orientations constrain the rotation as strongly as the centres do.
    """
    names = sorted(set(src) & set(dst))
    if len(names) < 2:
        raise ValueError(f"need at least 2 shared cameras to fit a similarity, got {len(names)}")
    cs = np.array([src[n].center for n in names])
    cd = np.array([dst[n].center for n in names])
    spread_s = np.linalg.norm(cs - cs.mean(0), axis=1).mean()
    spread_d = np.linalg.norm(cd - cd.mean(0), axis=1).mean()
    scale = spread_d / max(spread_s, 1e-12)
    ls, ld = max(spread_s, 1e-9), max(spread_s, 1e-9) * scale
    ps, pd = [cs], [cd]
    for k in range(3):
        ps.append(cs + ls * np.array([src[n].R[k] for n in names]))
        pd.append(cd + ld * np.array([dst[n].R[k] for n in names]))
    return umeyama(np.concatenate(ps), np.concatenate(pd))


def camera_center_errors(sfm: Mapping[str, Camera], gt: Mapping[str, Camera]) -> tuple[np.ndarray, dict[str, float]]:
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
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    q = o3d.core.Tensor(np.asarray(points, np.float32))
    return scene.compute_distance(q).numpy().astype(np.float64)
