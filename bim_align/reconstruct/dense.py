"""The dense as-built cloud (paper 2.2): COLMAP PatchMatch on CUDA, our torch MVS elsewhere.

Both methods write ``OUT/dense/dense.ply`` (coloured points in the SfM frame) and keep per-image
depth maps ``OUT/dense/depth/<stem>.npy``: float32 z-depth in SfM units, at the SfM camera's
resolution, in the pinhole geometry of its K (0 = invalid). The files are written through
``atomic_dir``, so a failed run never replaces a previous good ``dense/`` and a re-run replaces only
the files the stage wrote (``dense/building.ply`` and anyone else's files stay).
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping
from pathlib import Path

import cv2
import numpy as np

from bim_align.artifacts import DenseCloudArtifact, ReconstructionArtifact, SurveyArtifact
from bim_align.cameras import Camera
from bim_align.errors import InputError, StageError
from bim_align.io.colmap import SparseModel, read_sparse_model
from bim_align.io.images import read_image
from bim_align.reconstruct.config import DenseConfig
from bim_align.run_folder import RunFolder, atomic_dir, scratch_dir

COLMAP_MVS_SCRATCH = ("images", "sparse", "stereo", "fused.ply", "fused.ply.vis")
"""The COLMAP workspace entries under ``work/colmap_mvs/`` (cleared before each run; others stay)."""


def resolve_method(cfg: DenseConfig) -> str:
    import pycolmap

    if cfg.method == "auto":
        return "patch_match_cuda" if pycolmap.has_cuda else "torch_mvs"
    if cfg.method == "patch_match_cuda" and not pycolmap.has_cuda:
        raise InputError(
            "dense.method='patch_match_cuda' needs a CUDA build of pycolmap (pycolmap.has_cuda is "
            "False); use method='auto' or 'torch_mvs'"
        )
    return cfg.method


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> None:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    if not o3d.io.write_point_cloud(str(path), pc):
        raise StageError(f"could not write the dense cloud to {path}")


def read_ply_points(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points [N,3] float64, colours [N,3] uint8) of a point-cloud PLY."""
    import open3d as o3d

    pc = o3d.io.read_point_cloud(str(path))
    P = np.asarray(pc.points, np.float64)
    C = (
        (np.asarray(pc.colors) * 255).round().astype(np.uint8)
        if pc.has_colors()
        else np.zeros((len(P), 3), np.uint8)
    )
    return P, C


def depth_to_sfm_resolution(depth: np.ndarray, K_depth: np.ndarray, camera: Camera) -> np.ndarray:
    """Resample a z-depth map of a pinhole camera (same pose) into the SfM camera's pixel grid.

    Both cameras are pinhole with the same orientation, so target -> source pixels is affine and an
    inverse nearest-neighbour lookup is exact (no depth mixing across edges). ``warpAffine`` does it
    without full-size coordinate grids (four float64 grids were 640 MB at 20 MP).
    """
    M = K_depth @ np.linalg.inv(camera.K)
    # source pixel (integer-centred) of target pixel index (x, y): M @ (x + 0.5, y + 0.5, 1) - 0.5
    A = M[:2, :2]
    b = M[:2, :2] @ np.array([0.5, 0.5]) + M[:2, 2] - 0.5
    out = cv2.warpAffine(
        depth.astype(np.float32),
        np.hstack([A, b[:, None]]).astype(np.float64),
        (camera.width, camera.height),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )
    out[~np.isfinite(out)] = 0
    return np.maximum(out, 0).astype(np.float32)


def read_depth_map(path: str | Path, camera: Camera) -> np.ndarray:
    """A stored z-depth map (any size, pinhole geometry of the camera's K scaled to it) at ``camera``'s size.

    Depth maps may be kept at their stage's working size; a reader at another size rescales
    through here (nearest: no depth mixing across edges). 0 = invalid.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"depth map {p} is missing: rerun the dense stage")
    return rescale_depth(np.load(p), camera.width, camera.height)


def rescale_depth(z: np.ndarray, width: int, height: int) -> np.ndarray:
    """A depth map (z or inverse; 0 / non-finite = invalid) at ``width`` x ``height``, nearest, pixel centres kept.

    The map's camera is the same K scaled per axis to its grid, so the centre of target pixel x is
    source position (x + 0.5) * W / width - 0.5 (``cv2.resize``'s nearest rounds without the half-pixel terms).
    """
    z = np.asarray(z, np.float32)
    H, W = z.shape[:2]
    if (W, H) == (width, height):
        out = z.copy()
    else:
        sx, sy = W / width, H / height
        A = np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5]])
        out = cv2.warpAffine(
            z,
            A,
            (width, height),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
    out[~np.isfinite(out)] = 0
    return np.maximum(out, 0).astype(np.float32)


class SurveyImages(Mapping[str, np.ndarray]):
    """The survey's photos by name, decoded on access (BGR uint8) straight to the long side ``max_long_side``.

    The dense stage streams through it: no photo is held at full size, and none is kept after use.
    """

    def __init__(self, image_dir: str | Path, names: list[str], max_long_side: int | None):
        self.image_dir = Path(image_dir)
        self.names = list(names)
        self.max_long_side = max_long_side
        self.decoded = 0

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.names:
            raise KeyError(name)
        p = self.image_dir / name
        try:
            rgb = read_image(p, max_long_side=self.max_long_side)
        except InputError as e:
            raise InputError(
                f"image {name} of survey {self.image_dir} cannot be read any more; rescan the survey"
            ) from e
        self.decoded += 1
        return np.ascontiguousarray(rgb[..., ::-1])

    def __contains__(self, name: object) -> bool:
        return name in self.names  # Mapping's default would decode the photo to answer

    def __iter__(self) -> Iterator[str]:
        return iter(self.names)

    def __len__(self) -> int:
        return len(self.names)


def _torch_mvs(
    survey: SurveyArtifact, model: SparseModel, cfg: DenseConfig, out: Path, device: str
) -> tuple[int, dict]:
    import torch

    from bim_align.reconstruct.mvs import fuse, run_torch_mvs

    # ``device`` is accepted for the stage contract; the plane sweep runs on CPU tensors (on a GPU
    # machine COLMAP PatchMatch is the path 'auto' picks).
    del device
    prev = torch.get_num_threads()
    torch.set_num_threads(cfg.num_threads)
    try:
        t = time.perf_counter()
        # decoded one at a time, at the MVS working size, as run_torch_mvs reaches each view
        images = SurveyImages(survey.image_dir, sorted(model.cameras), cfg.max_image_size)
        read_s = time.perf_counter() - t
        views, depths, stats = run_torch_mvs(model, images, cfg)
    finally:
        torch.set_num_threads(prev)
    t = time.perf_counter()
    P, C, voxel = fuse(views, depths, cfg.fusion_voxel_factor)
    stats["fusion_s"] = round(time.perf_counter() - t, 3)
    stats["read_s"] = round(read_s, 3)
    stats["fusion_voxel"] = voxel
    if len(P) == 0:
        raise StageError(
            f"dense MVS of survey {survey.image_dir} kept no consistent depth: the views may overlap "
            "too little or lack texture; lower dense.min_ncc or dense.min_consistent_views"
        )
    write_ply(out / "dense.ply", P, C)
    t = time.perf_counter()
    (out / "depth").mkdir()
    for name, view in views.items():
        cam = model.cameras[name]
        d = depth_to_sfm_resolution(depths[name], view.camera.K, cam)
        np.save(out / "depth" / f"{Path(name).stem}.npy", d)
    stats["write_depth_s"] = round(time.perf_counter() - t, 3)
    return len(P), stats


def colmap_depths_to_sfm(
    mvs_dir: Path, model: SparseModel, out_depth: Path, input_type: str = "geometric"
) -> int:
    """Convert COLMAP workspace depth maps (undistorted cameras) into our per-image .npy depth maps."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(mvs_dir / "sparse"))
    n = 0
    for img in rec.images.values():
        if img.name not in model.cameras:
            continue
        f = mvs_dir / "stereo" / "depth_maps" / f"{img.name}.{input_type}.bin"
        if not f.is_file():
            continue
        dm = pycolmap.DepthMap()
        dm.read(str(f))
        D = np.asarray(dm.to_array(), np.float32)
        K_u = np.asarray(rec.cameras[img.camera_id].calibration_matrix(), np.float64)
        cam_u = rec.cameras[img.camera_id]
        # COLMAP may store depth at a reduced size (max_image_size): scale K to the map's grid.
        K_u = K_u.copy()
        K_u[0] *= D.shape[1] / cam_u.width
        K_u[1] *= D.shape[0] / cam_u.height
        np.save(
            out_depth / f"{Path(img.name).stem}.npy", depth_to_sfm_resolution(D, K_u, model.cameras[img.name])
        )
        n += 1
    return n


def _patch_match_cuda(
    survey: SurveyArtifact, model: SparseModel, sfm_dir: Path, cfg: DenseConfig, out: Path, work: Path
) -> tuple[int, dict]:
    import pycolmap

    stats: dict = {}
    # The COLMAP workspace is scratch: only what this stage made there before is cleared.
    with scratch_dir(work / "colmap_mvs", COLMAP_MVS_SCRATCH) as mvs_dir:
        t = time.perf_counter()
        pycolmap.undistort_images(
            str(mvs_dir),
            str(sfm_dir),
            survey.image_dir,
            image_names=sorted(model.cameras),
            output_type="COLMAP",
        )
        stats["undistort_s"] = round(time.perf_counter() - t, 3)
        t = time.perf_counter()
        pm = pycolmap.PatchMatchOptions(
            max_image_size=cfg.max_image_size,
            geom_consistency=True,
            window_radius=cfg.ncc_window // 2,
            filter_min_num_consistent=cfg.min_consistent_views,
        )
        pycolmap.patch_match_stereo(str(mvs_dir), workspace_format="COLMAP", options=pm)
        stats["patch_match_s"] = round(time.perf_counter() - t, 3)
        t = time.perf_counter()
        fusion = pycolmap.StereoFusionOptions(
            max_image_size=cfg.max_image_size,
            min_num_pixels=cfg.min_consistent_views + 1,
            max_depth_error=cfg.depth_rel_tolerance,
            max_reproj_error=2 * cfg.max_reproj_px,
        )
        fused = mvs_dir / "fused.ply"
        pycolmap.stereo_fusion(
            str(fused),
            str(mvs_dir),
            workspace_format="COLMAP",
            input_type="geometric",
            options=fusion,
            output_type="PLY",
        )
        stats["fusion_s"] = round(time.perf_counter() - t, 3)
        P, C = read_ply_points(fused)
        if len(P) == 0:
            raise StageError(f"COLMAP PatchMatch fusion of survey {survey.image_dir} produced no points")
        write_ply(out / "dense.ply", P, C)
        (out / "depth").mkdir()
        stats["depth_maps"] = colmap_depths_to_sfm(mvs_dir, model, out / "depth")
    return len(P), stats


def run_dense(
    survey: SurveyArtifact,
    recon: ReconstructionArtifact,
    cfg: DenseConfig,
    run: RunFolder,
    device: str = "cpu",
) -> DenseCloudArtifact:
    """Dense cloud and per-image depth maps for the registered views; writes ``OUT/dense/``."""
    t0 = time.perf_counter()
    c0 = time.process_time()
    sfm_dir = recon.path("images").parent if "images" in recon.files else run.sfm_dir
    model = read_sparse_model(sfm_dir)
    if len(model.cameras) < 2:
        raise InputError(
            f"the SfM model {sfm_dir} of survey {survey.image_dir} has {len(model.cameras)} registered "
            "view(s); dense stereo needs at least 2"
        )
    method = resolve_method(cfg)
    run.work_dir.mkdir(parents=True, exist_ok=True)
    with atomic_dir(run.dense_dir) as tmp:
        if method == "patch_match_cuda":
            n, stats = _patch_match_cuda(survey, model, sfm_dir, cfg, tmp, run.work_dir)
        else:
            n, stats = _torch_mvs(survey, model, cfg, tmp, device)
    art = DenseCloudArtifact(run_dir=str(run.root), method=method, n_points=n, depth_dir="dense/depth")
    art.add_file("dense", run.dense_ply)
    art.summary = {"points": n, "views": len(model.cameras), **stats}
    art.wall_s = time.perf_counter() - t0
    art.summary["wall_s"] = round(art.wall_s, 3)
    # CPU seconds of this process: on a shared machine wall time mostly measures the neighbours.
    art.summary["cpu_s"] = round(time.process_time() - c0, 3)
    return art
