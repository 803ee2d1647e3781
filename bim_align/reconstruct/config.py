"""Configs of the as-built reconstruction stages (paper section 2.2)."""

from __future__ import annotations

from typing import Literal

from bim_align.configbase import StageConfig


class SfmConfig(StageConfig):
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model for all images."""
    single_camera: bool = True
    """Share one set of intrinsics across the survey (one drone camera)."""
    matcher: Literal["auto", "exhaustive", "sequential", "vocabtree"] = "auto"
    """Matching strategy; 'auto' picks exhaustive up to `exhaustive_max_images`, else sequential with loops."""
    exhaustive_max_images: int = 120
    """Largest survey matched exhaustively under matcher='auto'."""
    sequential_overlap: int = 10
    """Neighbours matched on each side in sequential matching."""
    mapper: Literal["incremental", "global"] = "incremental"
    """COLMAP mapper."""
    max_image_size: int = 3200
    """SIFT extraction downscales larger images to this size (pixels, longest side)."""
    max_num_features: int = 8192
    """SIFT features kept per image."""
    min_registered_fraction: float = 0.5
    """SfM registering fewer than this fraction of usable images is an error."""
    num_threads: int = 2
    """CPU threads for extraction and matching."""
    vocab_tree_path: str = ""
    """COLMAP vocabulary tree file for matcher='vocabtree' and sequential loop detection ('' = none)."""
    random_seed: int = 0
    """Seed of COLMAP's RANSAC and mapper sampling."""
    refine_principal_point: bool = True
    """Refine the principal point in bundle adjustment: a wrongly centred one tilts every camera
    (on Herz-Jesu-P8 it halves the camera-centre error after a similarity fit)."""


class DenseConfig(StageConfig):
    method: Literal["auto", "patch_match_cuda", "torch_mvs"] = "auto"
    """Dense method; 'auto' uses COLMAP PatchMatch when pycolmap has CUDA, else our torch MVS."""
    max_image_size: int = 640
    """Longest side of the images the depth maps are computed at."""
    num_source_views: int = 4
    """Neighbouring views per reference view, chosen by SfM covisibility."""
    num_depth_planes: int = 128
    """Depth hypotheses of the plane sweep."""
    ncc_window: int = 7
    """Side of the NCC window in pixels."""
    min_consistent_views: int = 2
    """A depth survives when at least this many source views agree with it geometrically."""
    depth_rel_tolerance: float = 0.005
    """Relative depth disagreement under which two views agree."""
    max_free_space_violations: int = 1
    """Drop a depth that more than this many other views see past (edge fattening); -1 = no check."""
    free_space_margin: float = 0.03
    """Relative depth by which another view must see past a point to count as a violation."""
    shift_windows: bool = False
    """Score each pixel by the best NCC window containing it (shiftable windows: less edge fattening)."""
    max_reproj_px: float = 1.0
    """Forward-backward reprojection error (MVS pixels) under which two views agree."""
    min_ncc: float = 0.6
    """Pixels whose best NCC score (mean over the better half of the sources) is lower are dropped."""
    min_texture: float = 0.01
    """Pixels whose window intensity std (intensities in [0,1]) is lower are textureless and dropped."""
    depth_range_margin: float = 0.2
    """Relative widening of the per-view depth range taken from the visible sparse points."""
    min_triangulation_angle_deg: float = 3.0
    """Source views seeing the shared sparse points under a smaller median angle are ranked last."""
    refine_steps: int = 9
    """Hypotheses of the second, per-pixel sweep around the coarse winner (1 = no refinement)."""
    refine_span: float = 1.0
    """Half-width of a refinement sweep, in steps of the previous sweep."""
    refine_passes: int = 2
    """Refinement sweeps after the plane sweep (each shrinks the step by (refine_steps-1)/(2 refine_span))."""
    plane_chunk: int = 16
    """Depth hypotheses scored per batch (memory vs. speed)."""
    fusion_voxel_factor: float = 1.0
    """Fusion voxel size as a multiple of the median pixel footprint (depth / focal)."""
    num_threads: int = 1
    """Torch CPU threads of our MVS (2-thread OpenMP ran several times slower on a shared 2-core box)."""


class BuildingConfig(StageConfig):
    voxel_size_factor: float = 1.0
    """Voxel size for downsampling, as a multiple of the cloud's median neighbour spacing."""
    eps_factor: float = 4.0
    """DBSCAN eps as a multiple of the median neighbour spacing."""
    min_points: int = 10
    """DBSCAN min_points."""
    remove_ground: bool = True
    """Remove the dominant ground plane by RANSAC before clustering."""
    ground_distance_factor: float = 3.0
    """RANSAC inlier distance as a multiple of the median neighbour spacing."""
    smooth_neighbors: int = 24
    """Building points are projected onto the PCA plane of this many neighbours (0 = no smoothing)."""
    smooth_max_residual_factor: float = 1.0
    """Points farther than this many spacings from their local plane are dropped as strays."""
    ground_max_tilt_deg: float = 50.0
    """A ground plane's normal is at most this far from the cameras' mean image-up direction."""
    ground_candidates: int = 3
    """Planes extracted in turn (largest first) and checked for being the ground."""
    ransac_iterations: int = 1000
    """RANSAC iterations per plane."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"sfm": {}, "dense": {"max_image_size": 320, "num_depth_planes": 96}, "building": {}},
    "default": {"sfm": {}, "dense": {}, "building": {}},
    "paper": {"sfm": {}, "dense": {"max_image_size": 960}, "building": {}},
}
