"""The aligned BIM as a mesh in the SfM frame: ``OUT/aligned_bim.ply`` and ``.glb``.

Opened beside the dense cloud (CloudCompare, MeshLab, any glTF viewer) it shows the alignment in 3D.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from bim_align.errors import InputError
from bim_align.io.bim import load_mesh_npz
from bim_align.run_folder import atomic_file


def write_aligned_bim(
    bim_mesh_path: str | Path,
    T_bim_to_sfm: np.ndarray,
    out_ply: str | Path,
    out_glb: str | Path | None = None,
) -> trimesh.Trimesh:
    """Apply the BIM->SfM similarity ``x' = s R x + t`` to the BIM mesh and write PLY (and GLB).

    Vertex colours and face order are kept, so per-face element ids of ``bim/elements.json`` still
    index the written faces. Returns the transformed mesh.
    """
    bim_mesh_path = Path(bim_mesh_path)
    if not bim_mesh_path.is_file():
        raise InputError(
            f"BIM mesh {bim_mesh_path} not found: run the BIM stage first (it writes bim/mesh.npz)"
        )
    T = np.asarray(T_bim_to_sfm, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"bim_to_sfm must be a finite 4x4 matrix, got shape {T.shape}: check alignment.json")
    if abs(np.linalg.det(T[:3, :3])) < 1e-300:
        raise InputError("bim_to_sfm has a singular linear part (scale 0): check alignment.json")
    mesh = load_mesh_npz(bim_mesh_path)  # the float64 BIM
    # apply_transform on a similarity: trimesh keeps winding right for positive determinants,
    # which a Sim(3) (s > 0, det R = +1) always has.
    mesh.apply_transform(T)
    for out, ftype in ((out_ply, "ply"), (out_glb, "glb")):
        if out is None:
            continue
        with atomic_file(out) as tmp:
            mesh.export(tmp, file_type=ftype)
    return mesh
