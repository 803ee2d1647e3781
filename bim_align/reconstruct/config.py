"""Configs of the as-built reconstruction stages (paper section 2.2)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from bim_align.configbase import StageConfig


class SfmConfig(StageConfig):
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model for all images."""
    single_camera: bool = False
    """One set of intrinsics for every photo of one size, whatever their EXIF says; by default each
    EXIF make/model/focal/size group is one camera (a survey from two cameras keeps both)."""
    default_focal_length_factor: float = Field(1.2, gt=0, le=10)
    """Focal length guess (times the longest side) for photos whose EXIF gives none (COLMAP's default)."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """SIFT extraction and matching: 'auto' uses the GPU when pycolmap has CUDA."""
    matcher: Literal["auto", "exhaustive", "sequential", "spatial", "vocabtree"] = "auto"
    """Matching: 'auto' matches exhaustively up to `exhaustive_max_images`, beyond that spatially when
    most photos have GPS, else sequentially with retrieval loop closure."""
    exhaustive_max_images: int = Field(100, ge=2)
    """Largest survey matched exhaustively under matcher='auto' (pairs grow as N^2 beyond it)."""
    sequential_overlap: int = Field(10, ge=1)
    """Successors each photo is matched to in sequential matching (plus those 2^k further on)."""
    retrieval_neighbors: int = Field(8, ge=0)
    """Sequential matching: most similar photos (bag of words) each photo is also matched to, outside
    its sequence window: the loop closures and neighbouring flight lines (0 = none)."""
    spatial_neighbors: int = Field(30, ge=1)
    """Spatial matching: nearest photos by GPS position each photo is matched to."""
    spatial_max_distance_m: float = Field(150.0, gt=0)
    """Spatial matching: photos farther apart than this (GPS, metres) are not matched."""
    mapper: Literal["auto", "incremental", "global"] = "auto"
    """COLMAP mapper: 'auto' maps incrementally below `global_mapper_min_images` and globally (GLOMAP)
    from there, falling back to incremental when the global mapper registers fewer than
    `global_mapper_min_registered` of the images."""
    global_mapper_min_images: int = Field(100, ge=3)
    """Smallest survey mapper='auto' maps globally. Incremental mapping's global bundle adjustments grow
    faster than the survey (measured on the scale survey, `benchmarks/sfm_mapping.py`: 276 s at 100
    photos, 850 s at 200, exponent 1.62); the global mapper took 168 s and 394 s (1.23) with camera
    centres as accurate (7.8 / 7.9 mm against 7.6 / 8.7 mm; measured with GLOMAP's own principal point
    held fixed, the stage refines it as `refine_principal_point` says). Smaller surveys keep the
    incremental mapper every accuracy benchmark was measured with."""
    global_mapper_min_registered: float = Field(0.95, ge=0, le=1)
    """mapper='auto': a global model registering fewer than this share of the images is mapped again
    incrementally, and the model with more registered images is kept."""
    mapper_options: dict[str, bool | int | float] = {}
    """COLMAP's own mapper options set on top of ours, by name (fields of pycolmap's
    IncrementalPipelineOptions with mapper='incremental', GlobalPipelineOptions with mapper='global'),
    e.g. {ba_global_frames_ratio: 1.4}; they need the mapper named, and an unknown name is refused
    before any SfM work."""
    max_image_size: int = Field(3200, ge=64)
    """SIFT extraction downscales larger images to this size (pixels, longest side)."""
    max_num_features: int = Field(8192, ge=100)
    """SIFT features kept per image."""
    upsample_max_image_size: int = Field(1600, ge=0)
    """SIFT upsamples a photo first (COLMAP's first_octave=-1) only when its working long side is at
    most this; a larger one has features enough without, at a quarter of the memory and time."""
    extraction_memory_gb: float = Field(2.0, gt=0)
    """Memory SIFT extraction may use on the CPU: fewer threads than cores when one thread's
    scale space (about 70 bytes per pixel of its first octave) would not fit."""
    min_registered_fraction: float = Field(0.5, ge=0, le=1)
    """SfM registering fewer than this fraction of usable images is an error."""
    num_threads: int = Field(-1, ge=-1)
    """CPU threads for extraction, matching and mapping (-1 = every core)."""
    vocab_tree_path: str = ""
    """COLMAP vocabulary tree file for matcher='vocabtree' and sequential loop detection ('' = none)."""
    random_seed: int = Field(0, ge=0)
    """Seed of COLMAP's RANSAC and mapper sampling."""
    refine_principal_point: bool = True
    """Refine the principal point in bundle adjustment: a wrongly centred one tilts every camera
    (on Herz-Jesu-P8 it halves the camera-centre error after a similarity fit)."""
    georeference: bool = True
    """With GPS (EXIF or MCAP fixes), move the model into metric local East-North-Up coordinates."""
    gps_accuracy_m: float = Field(5.0, gt=0)
    """GPS position error (metres) under which a camera counts as agreeing with the GPS registration
    (a consumer drone receiver: a few metres; RTK: centimetres)."""
    min_gps_cameras: int = Field(5, ge=3)
    """Fewest registered cameras with agreeing GPS that a registration to ENU needs."""

    @model_validator(mode="after")
    def _options_name_their_mapper(self) -> SfmConfig:
        if self.mapper_options and self.mapper == "auto":
            raise ValueError(
                "sfm.mapper_options are one mapper's options: set sfm.mapper to 'incremental' or 'global' with them"
            )
        return self


class DenseConfig(StageConfig):
    method: Literal["auto", "patch_match_cuda", "torch_mvs"] = "auto"
    """Dense method; 'auto' uses COLMAP PatchMatch when pycolmap has CUDA, else our torch MVS."""
    max_image_size: int = Field(640, ge=32)
    """Longest side of the images the depth maps are computed at."""
    num_source_views: int = Field(4, ge=1)
    """Neighbouring views per reference view, chosen by SfM covisibility."""
    num_depth_planes: int = Field(128, ge=2)
    """Depth hypotheses of the plane sweep."""
    ncc_window: int = Field(7, ge=3)
    """Side of the NCC window in pixels."""
    min_consistent_views: int = Field(2, ge=0)
    """A depth survives when at least this many source views agree with it geometrically."""
    depth_rel_tolerance: float = Field(0.005, gt=0)
    """Relative depth disagreement under which two views agree."""
    max_free_space_violations: int = Field(1, ge=-1)
    """Drop a depth that more than this many other views see past (edge fattening); -1 = no check."""
    free_space_margin: float = Field(0.03, ge=0)
    """Relative depth by which another view must see past a point to count as a violation."""
    shift_windows: bool = False
    """Score each pixel by the best NCC window containing it (shiftable windows: less edge fattening)."""
    max_reproj_px: float = Field(1.0, gt=0)
    """Forward-backward reprojection error (MVS pixels) under which two views agree."""
    min_ncc: float = Field(0.6, ge=-1, le=1)
    """Pixels whose best NCC score (mean over the better half of the sources) is lower are dropped."""
    min_texture: float = Field(0.01, ge=0)
    """Pixels whose window intensity std (intensities in [0,1]) is lower are textureless and dropped."""
    depth_range_margin: float = Field(0.2, ge=0)
    """Relative widening of the per-view depth range taken from the visible sparse points."""
    min_triangulation_angle_deg: float = Field(3.0, ge=0, lt=90)
    """Source views seeing the shared sparse points under a smaller median angle are ranked last."""
    refine_steps: int = Field(9, ge=1)
    """Hypotheses of the second, per-pixel sweep around the coarse winner (1 = no refinement)."""
    refine_span: float = Field(1.0, gt=0)
    """Half-width of a refinement sweep, in steps of the previous sweep."""
    refine_passes: int = Field(2, ge=0)
    """Refinement sweeps after the plane sweep (each shrinks the step by (refine_steps-1)/(2 refine_span))."""
    plane_chunk: int = Field(16, ge=1)
    """Depth hypotheses scored per batch (memory vs. speed)."""
    fusion_voxel_factor: float = Field(1.0, gt=0)
    """Fusion voxel size as a multiple of the median pixel footprint (depth / focal)."""
    num_threads: int = Field(1, ge=1)
    """Torch CPU threads of our MVS (2-thread OpenMP ran several times slower on a shared 2-core box)."""


class BuildingConfig(StageConfig):
    voxel_size_factor: float = Field(1.0, gt=0)
    """Voxel size for downsampling, as a multiple of the cloud's median neighbour spacing."""
    eps_factor: float = Field(4.0, gt=0)
    """DBSCAN eps as a multiple of the median neighbour spacing."""
    min_points: int = Field(10, ge=1)
    """DBSCAN min_points."""
    remove_ground: bool = True
    """Remove the dominant ground plane by RANSAC before clustering."""
    ground_distance_factor: float = Field(3.0, gt=0)
    """RANSAC inlier distance as a multiple of the median neighbour spacing."""
    ground_noise_sigmas: float = Field(2.0, ge=0)
    """Points up to this many standard deviations of the ground's own MVS noise above the ground plane
    are ground too (the band is never below ``ground_distance_factor`` spacings; 0: spacings only). The
    noise is measured below the plane, where nothing stands. At 320 px MVS it was 1.3-3 spacings on the
    tuning zoo (0, 1, 6, 9) and 2.4 on the N = 100 scale survey (generator seed 0), whose 87 % ground
    then left a band of noise that became the largest DBSCAN cluster, taken for the building (building
    precision 0.00; 0.89 with this band). The band's points over the building's footprint (a wall's base)
    rejoin the building: without that, 2 sigmas cost up to 0.017 of recall on the tuning zoo, with it
    none (issue 16)."""
    smooth_neighbors: int = Field(24, ge=0)
    """Building points are projected onto the PCA plane of this many neighbours (0 = no smoothing)."""
    smooth_max_residual_factor: float = Field(1.0, gt=0)
    """Points farther than this many spacings from their local plane are dropped as strays."""
    ground_max_tilt_deg: float = Field(15.0, ge=0, le=60)
    """A ground plane's normal is at most this far from the cameras' gravity (level horizons). On the
    tuning surveys (generator seed 0, zoo 0/1/6/7) the ground came out within 0.8 deg of it; 15 deg leaves
    room for handheld roll and sloping sites and is the as-built up agreement of ``align.up_axis``,
    so no plane removed here is later reported as disagreeing with the cameras."""
    ground_candidates: int = Field(3, ge=1)
    """Planes extracted in turn (largest first) and checked for being the ground."""
    ransac_iterations: int = Field(1000, ge=1)
    """RANSAC iterations per plane."""
    footprint_filter: bool = True
    """Keep the clusters over the building's footprint seen from above (walls and roof cells, hole-filled);
    drop low clutter beside it and anything far above the roof (issue 14)."""
    footprint_cell_factor: float = Field(1.5, gt=0, le=20)
    """Footprint grid cell in median point spacings (2 let a scaffold's inner standards join the wall)."""
    semantic_model: str | None = "builtin:zoo_building"
    """Building points the photos call not building are dropped (issue 14): each point is projected into
    every view whose dense depth agrees with it, and this segmentation model (resolved like
    ``priors.surface_gate_model``: 'builtin:<name>' or a path to an .onnx with its class map) votes
    building or not there. None: no vote (geometry alone). A scaffold's boarded lifts and rails stand
    over the footprint as densely as a wall; the geometric rules kept 2-10 % scaffold points on the
    tuning scaffold sites, which stretched the initial scale by up to 7 %."""
    semantic_min_share: float = Field(0.3, ge=0, le=1)
    """A voted point stays when at least this share of the views that see it call it building."""
    semantic_min_views: int = Field(2, ge=1)
    """A point is dropped only when at least this many views see it (fewer: no evidence, kept)."""
    semantic_depth_factor: float = Field(4.0, gt=0)
    """A view sees a point when its dense depth there is within this many point spacings of the point's."""
    semantic_max_long_side: int = Field(640, ge=64)
    """Photos are read for the vote at most this long (the shipped model works at 320 x 240)."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"sfm": {}, "dense": {"max_image_size": 320, "num_depth_planes": 96}, "building": {}},
    "default": {"sfm": {}, "dense": {}, "building": {}},
    "paper": {"sfm": {}, "dense": {"max_image_size": 960}, "building": {}},
}
