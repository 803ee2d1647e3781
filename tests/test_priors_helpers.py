"""A tiny ground-truth scene for the priors tests (no SfM, no synthetic-survey dependency).

A box building on a ground plane with a box "tree" in front of it, seen by cameras on an arc.
Ray casting gives ground-truth labels and z-depth; surface samples give the dense and building
clouds; a COLMAP text model holds the cameras and sparse points with their visibility. Also tiny
ONNX models built with onnx.helper.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.geometry import look_at
from bim_align.priors.synthetic_inputs import write_colmap_text

SKY, BUILDING, GROUND, TREE = 0, 1, 2, 3
LABEL_NAMES = {SKY: "sky", BUILDING: "building", GROUND: "ground", TREE: "tree"}


def box(lo, hi):
    import trimesh

    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    m = trimesh.creation.box(extents=hi - lo)
    m.apply_translation((lo + hi) / 2)
    return m


@dataclass
class Scene:
    root: Path
    cameras: dict[str, Camera]
    labels: dict[str, np.ndarray]
    depth: dict[str, np.ndarray]
    building_mesh: object
    bim_to_world: np.ndarray
    """4x4 similarity of the BIM file (mm, own frame) into the world (= SfM) frame."""


def make_scene(
    root: Path, n_views: int = 6, width: int = 160, height: int = 120, seed: int = 0, tree: bool = True
) -> Scene:
    import open3d as o3d
    import trimesh

    rng = np.random.default_rng(seed)
    root = Path(root)
    building = box([-5, -4, 0], [5, 4, 6])
    parts = {BUILDING: building, GROUND: box([-40, -40, -0.2], [40, 40, 0.0])}
    if tree:
        parts[TREE] = box([-1.5, -9.5, 0], [1.0, -7.0, 4.0])
    scene = o3d.t.geometry.RaycastingScene()
    geom_label = {}
    for lab, m in parts.items():
        gid = scene.add_triangles(
            o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
            o3d.core.Tensor(np.asarray(m.faces, np.uint32)),
        )
        geom_label[gid] = lab
    K = np.array([[140.0, 0, width / 2], [0, 140.0, height / 2], [0, 0, 1]])
    cams: dict[str, Camera] = {}
    angles = np.linspace(-np.pi / 2 - 0.6, -np.pi / 2 + 0.6, n_views)  # an arc facing the tree side (-y)
    for i, a in enumerate(angles):
        c = np.array([18 * np.cos(a), 18 * np.sin(a), 7.0])
        name = f"{i:04d}.png"
        cams[name] = Camera(
            name,
            K.copy(),
            look_at(c, np.array([0, 0, 2.5])),
            width,
            height,
            "PINHOLE",
            [140.0, 140.0, width / 2, height / 2],
        )
    (root / "images").mkdir(parents=True, exist_ok=True)
    labels, depth = {}, {}
    colors = {SKY: (150, 190, 235), BUILDING: (170, 160, 150), GROUND: (120, 95, 60), TREE: (40, 120, 40)}
    for name, cam in cams.items():
        u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
        o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
        ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))
        t = ans["t_hit"].numpy()
        gid = ans["geometry_ids"].numpy()
        hit = np.isfinite(t)
        lab = np.zeros(len(t), np.uint8)
        lab[hit] = [geom_label[int(g)] for g in gid[hit]]
        z = np.where(hit, t * (d @ cam.R.T)[:, 2], 0.0).astype(np.float32)
        labels[name] = lab.reshape(height, width)
        depth[name] = z.reshape(height, width)
        nrm = ans["primitive_normals"].numpy()
        shade = 0.75 + 0.25 * np.abs(nrm @ np.array([0.3, -0.5, 0.8]))
        img = np.array([colors[int(k)] for k in lab], np.float64) * np.where(hit, shade, 1.0)[:, None]
        img = img.reshape(height, width, 3) + rng.normal(0, 4, (height, width, 3))
        cv2.imwrite(str(root / "images" / name), np.clip(img, 0, 255).astype(np.uint8)[..., ::-1])
    # the BIM: the building in mm, its own frame rotated 30 degrees about Z and offset
    ang = np.deg2rad(30)
    Rz = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1]])
    bim_to_world = np.eye(4)
    bim_to_world[:3, :3] = 0.001 * Rz
    bim_to_world[:3, 3] = [1.0, -2.0, 0.5]
    world_to_bim = np.linalg.inv(bim_to_world)
    bim = building.copy()
    bim.apply_transform(world_to_bim)
    # run/bim/ as the load-bim stage writes it (the float64 mesh.npz the priors stages read)
    from bim_align.priors.synthetic_inputs import bim_artifact_for_mesh
    from bim_align.run_folder import RunFolder

    bim_artifact_for_mesh(RunFolder(root), np.asarray(bim.vertices), np.asarray(bim.faces), "mm", 0.1)

    # clouds: even surface samples (building without its hidden bottom face)
    def sample(m, n):
        pts, _ = trimesh.sample.sample_surface(m, n, seed=seed)
        return pts[pts[:, 2] > 1e-3] if m is building else pts

    b_pts = sample(building, 6000)
    others = [sample(m, 8000 if lab == GROUND else 2000) for lab, m in parts.items() if lab != BUILDING]
    dense_pts = np.concatenate([b_pts, *others])
    (root / "dense" / "depth").mkdir(parents=True, exist_ok=True)
    for path, pts in ((root / "dense" / "building.ply", b_pts), (root / "dense" / "dense.ply", dense_pts)):
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        o3d.io.write_point_cloud(str(path), pc)
    for name, z in depth.items():
        zz = z.copy()
        zz[rng.random(zz.shape) < 0.05] = 0  # holes, as a real dense stage leaves
        np.save(root / "dense" / "depth" / f"{Path(name).stem}.npy", zz)
    write_colmap_text(
        root / "sfm", cams, dense_pts[rng.choice(len(dense_pts), 1500, replace=False)], depth, 0.02
    )
    return Scene(root, cams, labels, depth, building, bim_to_world)


# --- tiny ONNX models -----------------------------------------------------------------------------


def onnx_conv_segmenter(path: Path, weights: np.ndarray, bias: np.ndarray, hw=(32, 32)) -> Path:
    """A 1x1 conv producing C logits from the 3 normalised channels, at half resolution."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    C = weights.shape[0]
    W = numpy_helper.from_array(weights.reshape(C, 3, 1, 1).astype(np.float32), "W")
    B = numpy_helper.from_array(bias.astype(np.float32), "B")
    nodes = [
        helper.make_node("Conv", ["pixel_values", "W", "B"], ["full"]),
        helper.make_node("AveragePool", ["full"], ["logits"], kernel_shape=[2, 2], strides=[2, 2]),
    ]
    g = helper.make_graph(
        nodes,
        "seg",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, *hw])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, C, hw[0] // 2, hw[1] // 2])],
        [W, B],
    )
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def onnx_depth(path: Path, w: np.ndarray, b: float) -> Path:
    """Predicted inverse depth = w . normalised RGB + b, as [1,1,h,w] with a dynamic size."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    W = numpy_helper.from_array(np.asarray(w, np.float32).reshape(1, 3, 1, 1), "W")
    B = numpy_helper.from_array(np.asarray([b], np.float32), "B")
    g = helper.make_graph(
        [helper.make_node("Conv", ["image", "W", "B"], ["depth"])],
        "depth",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, "h", "w"])],
        [helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, "h", "w"])],
        [W, B],
    )
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def onnx_prompt_pair(enc_path: Path, dec_path: Path, colors: np.ndarray, hw=(32, 32)) -> tuple[Path, Path]:
    """Encoder: identity features [1,3,h,w]. Decoder: for prompt p, one instance whose logit is
    high where the pixel is near colour ``colors[p]`` (in normalised units); score 0.9."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    ge = helper.make_graph(
        [helper.make_node("Identity", ["image"], ["image_embeddings"])],
        "enc",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, *hw])],
        [helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, 3, *hw])],
    )
    onnx.save(helper.make_model(ge, opset_imports=[helper.make_opsetid("", 17)]), str(enc_path))
    P = len(colors)
    cols = numpy_helper.from_array(np.asarray(colors, np.float32).reshape(P, 3, 1, 1), "colors")
    one = numpy_helper.from_array(np.asarray([1.0], np.float32), "one")
    axes1 = numpy_helper.from_array(np.asarray([1], np.int64), "axes1")
    axes0 = numpy_helper.from_array(np.asarray([0], np.int64), "axes0")
    nodes = [
        helper.make_node("Gather", ["colors", "prompt_ids"], ["c"], axis=0),  # [P,3,1,1]
        helper.make_node("Sub", ["image_embeddings", "c"], ["diff"]),  # [P,3,h,w]
        helper.make_node("Mul", ["diff", "diff"], ["sq"]),
        helper.make_node("ReduceSum", ["sq", "axes1"], ["d2"], keepdims=1),  # [P,1,h,w]
        helper.make_node("Sub", ["one", "d2"], ["masks"]),  # > 0 near the colour
        helper.make_node("Shape", ["prompt_ids"], ["np"]),
        helper.make_node(
            "ConstantOfShape", ["np"], ["s0"], value=helper.make_tensor("v", TensorProto.FLOAT, [1], [0.9])
        ),
        helper.make_node("Unsqueeze", ["s0", "axes1"], ["scores"]),  # [P,1]
    ]
    del axes0
    gd = helper.make_graph(
        nodes,
        "dec",
        [
            helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, 3, *hw]),
            helper.make_tensor_value_info("prompt_ids", TensorProto.INT64, ["P"]),
        ],
        [
            helper.make_tensor_value_info("masks", TensorProto.FLOAT, ["P", 1, *hw]),
            helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["P", 1]),
        ],
        [cols, one, axes1],
    )
    onnx.save(helper.make_model(gd, opset_imports=[helper.make_opsetid("", 17)]), str(dec_path))
    return enc_path, dec_path
