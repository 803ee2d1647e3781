"""BIM files of synthetic sites: the frame a BIM is written in, and OBJ/PLY/GLB writers.

The BIM frame is the design frame turned so the file's up axis is Y or Z, in mm/cm/m, with a far
origin: x_b = A_up x_d / unit + origin. A writer pairs with a ``quantise`` function that returns
the coordinates exactly as the file stores them (OBJ: 4 decimals; PLY: float32; GLB: float32
vertices around a node translation that carries the far origin, as exporters do), so
annotations are made from what a reader of the file gets.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from bim_align.errors import InputError

UNIT_M = {"mm": 0.001, "cm": 0.01, "m": 1.0}
"""Metres per BIM unit."""

BIM_DECIMALS = 4
"""Decimals of an OBJ BIM's coordinates (0.1 um in mm)."""
BIM_FORMATS = ("obj", "ply", "glb")

# Design z -> BIM y for a Y-up file (a rotation: x stays, y_d -> -z_b).
_Y_UP = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])


def bim_from_design(up_axis: str, units: str, origin_m: np.ndarray) -> np.ndarray:
    """4x4 similarity design (metres, Z-up) -> BIM file frame."""
    if units not in UNIT_M:
        raise InputError(f"synthetic BIM units {units!r} unknown; use one of {', '.join(UNIT_M)}")
    A = {"Z": np.eye(3), "Y": _Y_UP}[up_axis]
    M = np.eye(4)
    M[:3, :3] = A / UNIT_M[units]
    M[:3, 3] = np.asarray(origin_m, dtype=np.float64) / UNIT_M[units]
    return M


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, header: list[str]) -> None:
    lines = [f"# {h}" for h in header]
    lines += [f"v {x:.{BIM_DECIMALS}f} {y:.{BIM_DECIMALS}f} {z:.{BIM_DECIMALS}f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Binary little-endian PLY (float32 xyz, optional uchar rgb per vertex, int32 triangles)."""
    head = [
        "ply",
        "format binary_little_endian 1.0",
        f"element vertex {len(vertices)}",
        "property float x",
        "property float y",
        "property float z",
    ]
    vdt = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if colors is not None:
        head += ["property uchar red", "property uchar green", "property uchar blue"]
        vdt += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    head += [f"element face {len(faces)}", "property list uchar int vertex_indices", "end_header"]
    v = np.zeros(len(vertices), dtype=vdt)
    v["x"], v["y"], v["z"] = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    if colors is not None:
        v["red"], v["green"], v["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    f = np.zeros(len(faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"] = 3
    f["i"] = faces
    with open(path, "wb") as fh:
        fh.write(("\n".join(head) + "\n").encode("ascii"))
        fh.write(v.tobytes())
        fh.write(f.tobytes())


def write_glb(path: Path, vertices: np.ndarray, faces: np.ndarray, node_origin: np.ndarray) -> None:
    """One-node glTF binary: float32 vertices relative to ``node_origin``, which the node's
    translation holds (a JSON number, so the far origin keeps full precision)."""
    import trimesh

    local = (vertices - node_origin).astype(np.float32)
    mesh = trimesh.Trimesh(local, faces, process=False)
    scene = trimesh.Scene()
    T = np.eye(4)
    T[:3, 3] = node_origin
    scene.add_geometry(mesh, node_name="building", geom_name="building", transform=T)
    path.write_bytes(scene.export(file_type="glb"))


def bim_writer(
    fmt: str, header: list[str], node_origin: np.ndarray | None = None
) -> tuple[Callable[[Path, np.ndarray, np.ndarray], None], Callable[[np.ndarray], np.ndarray]]:
    """(write(path, vertices, faces), quantise(points)) for a BIM file format."""
    if fmt == "obj":
        return (lambda p, v, f: write_obj(p, v, f, header)), (lambda x: np.round(x, BIM_DECIMALS))
    if fmt == "ply":
        return (lambda p, v, f: write_ply(p, v, f)), (lambda x: np.asarray(x, np.float32).astype(np.float64))
    if fmt == "glb":
        o = np.round(np.zeros(3) if node_origin is None else np.asarray(node_origin, np.float64))
        return (
            (lambda p, v, f: write_glb(p, v, f, o)),
            (lambda x: (np.asarray(x, np.float64) - o).astype(np.float32).astype(np.float64) + o),
        )
    raise InputError(f"synthetic BIM format {fmt!r} unknown; use one of {', '.join(BIM_FORMATS)}")
