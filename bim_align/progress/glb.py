"""``progress/elements.glb``: the BIM coloured by status, with the as-built points, for any glTF viewer.

One mesh per status (named by it, one PBR colour each: ``STATUS_COLORS``) and one point cloud
(``asbuilt``, its own colours). glTF is metres and Y-up, so the scene's root node scales BIM units
to metres (when the unit is known) and turns the BIM's up axis onto +Y; the geometry is stored
about the BIM's bounding-box centre (float32 keeps mm there), which the scene's ``extras`` record
(``bim_centre``, in BIM units) with the element ids per status mesh.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from bim_align.progress.status import STATUSES, status_rgb
from bim_align.progress.views import up_vector
from bim_align.run_folder import atomic_file


def up_to_y(up_axis: str | Sequence[float] | np.ndarray | None) -> np.ndarray:
    """3x3 rotation taking the BIM's up axis (a name, a 3-vector, or None for z) onto +Y (glTF's up)."""
    a = up_vector(up_axis)
    y = np.array([0.0, 1.0, 0.0])
    c = float(a @ y)
    if c > 1 - 1e-12:
        return np.eye(3)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    k = np.cross(a, y)
    s = np.linalg.norm(k)
    k /= s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * K + (1 - c) * K @ K


def elements_scene(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_element: np.ndarray,
    element_ids: Sequence[str],
    status_of: dict[str, str],
    points: np.ndarray | None = None,
    point_colors: np.ndarray | None = None,
    m_per_unit: float | None = None,
    up_axis: str | Sequence[float] | np.ndarray | None = "z",
    max_points: int = 200_000,
    seed: int = 0,
) -> trimesh.Scene:
    """The scene of ``elements.glb``; elements missing from ``status_of`` go into a ``no_record`` mesh."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    fe = np.asarray(face_element, dtype=np.int64)
    centre = 0.5 * (V.min(0) + V.max(0))
    root = np.eye(4)
    root[:3, :3] = (m_per_unit or 1.0) * up_to_y(up_axis)
    scene = trimesh.Scene()
    el_status = np.array([status_of.get(str(i), "no_record") for i in element_ids], dtype=object)
    groups: dict[str, list[str]] = {}
    for st in (*STATUSES, "no_record"):
        keep = el_status[fe] == st if len(fe) else np.zeros(0, bool)
        if not keep.any():
            continue
        used, inv = np.unique(F[keep], return_inverse=True)
        mesh = trimesh.Trimesh((V[used] - centre).astype(np.float32), inv.reshape(-1, 3), process=False)
        rgb = [round(255 * c) for c in status_rgb(None if st == "no_record" else st)]
        mesh.visual = trimesh.visual.TextureVisuals(
            material=trimesh.visual.material.PBRMaterial(
                name=st,
                baseColorFactor=[*rgb, 255],
                metallicFactor=0.0,
                roughnessFactor=0.9,
                doubleSided=True,
            )
        )
        scene.add_geometry(mesh, geom_name=st, node_name=st, transform=root)
        groups[st] = [str(element_ids[k]) for k in np.flatnonzero(el_status == st)]
    if points is not None and len(points):
        P = np.asarray(points, dtype=np.float64)
        C = None if point_colors is None else np.asarray(point_colors)
        if len(P) > max_points:  # a viewer does not need every point; a seeded subsample keeps it small
            pick = np.sort(np.random.default_rng(seed).choice(len(P), max_points, replace=False))
            P, C = P[pick], (None if C is None else C[pick])
        cols = None
        if C is not None:
            cols = np.concatenate([C[:, :3].astype(np.uint8), np.full((len(C), 1), 255, np.uint8)], axis=1)
        scene.add_geometry(
            trimesh.PointCloud((P - centre).astype(np.float32), colors=cols),
            geom_name="asbuilt",
            node_name="asbuilt",
            transform=root,
        )
    scene.metadata["bim_centre"] = centre.tolist()
    scene.metadata["elements_by_status"] = groups
    return scene


def write_elements_glb(path: str | Path, scene: trimesh.Scene) -> None:
    with atomic_file(path) as tmp:
        tmp.write_bytes(scene.export(file_type="glb"))
