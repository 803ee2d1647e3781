"""Configs of the alignment stages (paper sections 2.3-2.5, 3.3)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, PositiveFloat

from bim_align.configbase import StageConfig


class VerifyConfig(StageConfig):
    """Scoring a pose by what the cameras saw (``bim_align.align.verify``) and what counts as confident."""

    views: int = Field(12, ge=1)
    """Registered views used (spread over the camera centres)."""
    width: int = Field(80, ge=8)
    """Verification render width in pixels (the height follows the camera's aspect)."""
    depth_tolerance: float = Field(0.02, gt=0)
    """BIM and observed depth agree within this fraction of the as-built building's diagonal."""
    fine_tolerance: float = Field(0.005, gt=0.0)
    """Tighter agreement for the fine-support term (a facade's relief, a closed wall's front from its back)."""
    w_fine: float = Field(0.5, ge=0.0)
    """Weight of the fine-support term (MVS noise keeps it small for every pose; exact depth lets it decide)."""
    w_support: float = Field(1.0, ge=0)
    """Weight of the depth-support term."""
    w_silhouette: float = Field(0.5, ge=0)
    """Weight of the visible-BIM vs building-pixels IoU."""
    w_footprint: float = Field(0.25, ge=0)
    """Weight of the paper's footprint score (divided by 3)."""
    w_violation: float = Field(1.0, ge=0)
    """Weight of the free-space violation term."""
    w_back: float = Field(1.0, ge=0)
    """Weight of the share of visible BIM pixels seen from the back of their face."""
    min_score: float = 0.7
    """Confidence is low below this verification score. Calibrated on generator seeds 0-2 through SfM and
    the CPU dense stage: the true pose scores 0.99-1.14, the truth turned 10 deg about the vertical 0.60-0.85,
    20 deg 0.44-0.64, scaled by 0.9 0.67-0.83 (ground-truth depth scores higher: 1.4-1.6 at the truth)."""
    min_support: float = Field(0.25, ge=0, le=1)
    """Confidence is low below this depth support."""
    max_violation: float = Field(0.15, ge=0, le=1)
    """Confidence is low above this free-space violation."""
    min_margin: float = Field(0.03, ge=0)
    """Confidence is low when a materially different pose scores within this of the chosen one."""
    min_margin_t: float | None = Field(3.0, gt=0)
    """... unless the chosen pose wins view after view: a positive margin under ``min_margin`` still counts
    when the paired t statistic of the per-view score differences (``verify.view_consistency``, over the
    ``views`` selected views) is at least this (3.0: one-sided p about 0.006 over 12 views, a convention, not
    fitted). On the tuning runs every near tie at the initial stage (180-degree twins of near-symmetric
    footprints, margins 0.009-0.027: zoo 7, 19, 31, 43) had the right pose chosen, winning 10-12 of 12 views,
    t 2.2-8.3; the truth against its twin on generator seed 0 wins 12 of 12, t 42. Not where the initial stage's
    edge tie-break fitted a tied rival's edges better (``confidence.edges_prefer_rival``; on the tuning runs only
    where t was under 3 anyway: zoo 7, 31). None: the margin alone decides."""
    min_up_cos: float = Field(0.9, ge=-1, le=1)
    """Confidence is low when a known BIM up axis lands farther from the as-built up than this cosine."""
    ground_tie: float = Field(0.2, ge=0.0)
    """Candidates within this score of the best are a tie (repeating storeys, a BIM turned over) ..."""
    underground_margin: float = Field(0.1, ge=0.0, le=1.0)
    """... which the one putting this share of the BIM's surface less below the as-built ground wins."""
    distinct_deg: float = Field(5.0, gt=0)
    """Poses at least this far apart in rotation (or ``distinct_scale`` in scale) are different answers."""
    distinct_scale: float = Field(0.05, gt=0)
    """Relative scale difference that makes two poses different answers."""
    max_occluded: float = Field(0.35, ge=0, le=1)
    """Sub-pixel trust of the final (fine) stage: low above this share of the BIM's observed pixels with something
    in front of the BIM (the ``occluded`` term: scaffold, crane, containers in the masks and depth it fits).
    Tuning runs (zoo seeds 0, 1, 2, 7, 9, base demo): 0.07-0.20 whether the fine result was good or not; at the
    truth on a clean generator site 0.12 (the 80-px verification's edges), so only a gross share counts."""
    min_mask_iou: float = Field(0.5, ge=0, le=1)
    """Sub-pixel trust: low when the refined masks' median M0/M1 IoU (``priors/summary.json``) is below this
    (tuning runs: 0.73-0.96; below one half the masks the fine stage fitted are mostly not the BIM)."""
    max_refine_shift: float = Field(0.00125, gt=0, le=0.1)
    """Sub-pixel trust: low when the fine stage moved its start (the ICP-polished coarse result) by more than
    this fraction of the photos' diagonal (0.5 px at 320x240). The two are estimates from different evidence
    (the photos, the building cloud's geometry); where they disagree by more than half a pixel nothing vouches
    for either at the manual baseline's 0.1-0.2 px. Tuning runs (zoo seeds 0, 1, 2, 7, 9; 320x240): 0.56, 0.61 px
    for the sub-pixel failures (fine 4.6x and 5.1x the manual baseline, zoo 0 and 9), 0.45 px for the good
    zoo 1 (1.3x); 0.64 px on a base-generator demo run whose fine stage rightly corrected a clutter-biased ICP
    scale (0.54x: a false low, the price of never vouching for an unbacked sub-pixel result)."""
    refine_shift_t: float | None = Field(3.0, gt=0)
    """... and the verification referees it too: a shift over ``max_refine_shift`` does not count where the
    verification prefers the moved (photometric) result over its start view after view, the paired t of the
    per-view score differences (``verify.view_consistency``) at least this (3.0, the convention of
    ``min_margin_t``, not fitted): the building cloud's geometry then vouches for the move. On the 14 tuning
    runs of stop 35 (zoo 0, 2, 5, 6, 7, 9, 11, 14, 19, 23, 31, 35, 43, 47) the shift fired on five; t 3.39 on zoo
    5 and 1.80 on zoo 47 (1.43x and 1.26x the manual baseline, the runs it alone made low), 1.57 / 1.88 on zoo 7
    (3.55x) / 31 and -26 on zoo 35, whose 3DGS result went astray (3.2 px) before the edge polish found its way
    back (``benchmarks/refine_shift.py``). None: the shift is judged without it."""
    max_edge_split: float = Field(0.0002, gt=0, le=0.1)
    """Sub-pixel trust, only where the fine stage's edge polish was applied with ``edge_split_check``: the edge
    fits on the even and on the odd views, both from the polished pose, then referee ``max_refine_shift``: a
    photometric/geometric disagreement counts only when these two also end further apart than this fraction of
    the photos' diagonal (0.08 px at 320x240). Tuning runs (320x240, after the polish; refine shift, split,
    fine / manual): zoo 9 0.61 / 0.117 px, 3.9x; zoo 0 0.56 / 0.114 px, 2.2x; zoo 1 0.45 / 0.198 px, 0.43x;
    generator seed 0 0.68 / 0.054 px, 0.81x; demo 0.64 / 0.053 px, 0.79x. The refine shift alone calls the last
    two low (false lows); refereed, the low ones are zoo 9 and 0. Five runs for two bounds, so a candidate
    rule; on in the quick and default presets (``fine.edge_split_check``) because on every tuning run it turned
    no failure high and both false lows high."""
    max_refine_scale_change: float = Field(0.015, gt=0)
    """Sub-pixel trust: low when the fine stage changed its start's scale by more than this fraction (tuning
    runs: up to 0.8 %, and a 0.76 % correction of a clutter-biased ICP scale gave the best result, 0.54x the
    manual baseline: the size of the correction does not say whether it went far enough)."""


class InitConfig(StageConfig):
    n_samples: int = Field(20000, ge=100)
    """Points sampled on the BIM for scale, PCA and footprint scoring."""
    footprint_resolution: int = Field(128, ge=8)
    """Footprint raster cells along the scene's longest extent."""
    use_up_prior: bool = True
    """Break near-ties between candidates with the reconstruction's up direction (beyond the paper)."""
    tie_tolerance: float = Field(0.05, ge=0)
    """Candidates whose score is within this of the best are treated as tied."""
    extent_percentile: float = Field(1.0, ge=0, lt=50)
    """Percent trimmed at each end of the principal-frame extents used for scale (robust to stray points)."""
    footprint_closing: int = Field(1, ge=0)
    """Binary closing iterations applied to both footprints (fills gaps between sampled points)."""
    uniform_cells: int = Field(64, ge=4)
    """Both clouds are voxel-thinned to this many cells along their longest extent before PCA (even density)."""
    refine_steps_deg: list[PositiveFloat] = [10.0, 5.0, 2.0, 0.5]
    """Rotation steps of the local footprint-score search after PCA (empty: the paper's PCA only)."""
    refine_top: int = Field(3, ge=1)
    """How many of the best PCA candidates (and of the yaw sweep's best yaws) get the local search."""
    up_yaw_search: bool = True
    """With both up directions known: map the BIM's up onto the reconstruction's and search only the yaw (beyond the paper)."""
    yaw_step_deg: float = Field(5.0, gt=0, le=180)
    """Step of the up-constrained yaw sweep, before the local search."""
    plan_upper_fraction: float = Field(0.5, ge=0.0, lt=1.0)
    """Verified candidates' yaw search: the plan footprint and the scale compare only the points above this
    fraction of each cloud's height range (a basement, foundations or a podium wider than the building do not
    count; 0: all points, as the footprint-only ``up_yaw_search``)."""
    facade_planes: int = Field(1, ge=0)
    """A BIM thin along one axis (facade-only): its plane is also put onto this many of the as-built's largest
    vertical planes facing the cameras (0: off)."""
    verify: VerifyConfig = Field(default_factory=VerifyConfig)
    """How candidates (and every later stage) are scored against the photos; the init stage records it."""
    verified: bool = True
    """Hypothesise, refine each candidate by ICP and choose by verification against the photos (beyond the paper)."""
    yaw_peaks: int = Field(2, ge=1)
    """Distinct peaks of the yaw sweep kept per BIM up hypothesis, each with its 90/180/270-degree turns."""
    scale_factors: list[PositiveFloat] = Field([1.0, 1.4], min_length=1)
    """Start scales of each up-consistent candidate, as factors of its extent-based scale (above 1: BIM parts
    no camera sees, a basement or foundations, make the extents' scale too small)."""
    candidate_icp_samples: int = Field(3000, ge=10)
    """BIM samples (and at most as many cloud points) of each candidate's cheap ICP."""
    candidate_icp_iterations: int = Field(30, ge=0)
    """ICP iterations per pass of each candidate's cheap ICP."""
    refit_top: int = Field(4, ge=0)
    """Best verified candidates whose scale and centre are re-estimated from the visible BIM only."""
    refit_iterations: int = Field(3, ge=0)
    """Visible-set / scale / ICP rounds of that re-estimate."""
    storey_shifts: bool = True
    """Those re-fitted candidates also moved a storey up and down along the as-built up (the BIM's floor
    levels' spacing), each kept as a candidate when it verifies better: repeating storeys leave the ICP in
    the basin a storey off when the cloud lacks the BIM's basement or unbuilt top floors."""
    edge_tie_break: bool = True
    """Where the verification's margin is below ``verify.min_margin``, fit the BIM's visible edges to a few
    photos from each tied candidate and take the one whose edge cost ends clearly lowest
    (``align/edge_tie.py``; beyond the paper). Tuning runs (quick; ``benchmarks/edge_tie.py`` on finished
    run folders): it acts only on the two tied ones of seven. Zoo 2 (facade-only):
    the verification took a half turn (179 deg; the four half turns scored 1.001-1.022); the edge costs
    were 0.0352 for the right pose against 0.0374-0.0391 for the turns (5.9 % lead): taken. Zoo 7
    (steel frame, near-symmetric; two distinct tied poses): 0.0374 both (0.1 %): the verification's
    choice (the right one) stands; 57 s and 13 s on loaded cores. Zoo 0, 1, 9, generator seed 0 and the
    demo had margins of 0.08-0.87: not run."""
    edge_tie_top: int = Field(4, ge=2)
    """At most this many tied candidates (the verification's choice and its best distinct rivals) are fitted."""
    edge_tie_views: int = Field(12, ge=1)
    """Photos the tie-break fits on, spread evenly over the survey."""
    edge_tie_long_side: int = Field(1024, ge=64)
    """The tie-break's working size (long side of each photo, px)."""
    edge_tie_min_gain: float = Field(0.03, ge=0, le=1)
    """The lowest edge cost must be this much (relative) below every other tied candidate's to overrule the
    verification (tuning: 5.9 % where the verification was wrong, 0.1 % between a symmetric pair)."""


class IcpConfig(StageConfig):
    enabled: bool = False
    """Run the ICP-with-scale peer as a stage."""
    max_iterations: int = Field(50, ge=1)
    """ICP iterations per phase."""
    distance_factor: float = Field(5.0, gt=0)
    """Correspondence distance as a multiple of the building cloud's point spacing."""
    coarse_fractions: list[PositiveFloat] = [0.1, 0.03]
    """Earlier point-to-point passes: correspondence distance as fractions of the building's diagonal."""
    n_samples: int = Field(20000, ge=100)
    """Points sampled on the BIM (and at most kept of the building cloud)."""
    chain: bool = False
    """Make ICP's result the run's bim_to_sfm (later stages start from it); default: a peer row only."""


class EdgeFitConfig(StageConfig):
    """The model-based edge fit (``align/edge_fit.py``): BIM feature edges against the photos' gradients."""

    radii_px: list[PositiveFloat] = [3.0, 1.5, 0.75]
    """Search half-widths along each edge's normal, coarse to fine, in working-size pixels."""
    iterations: int = Field(20, ge=1, le=50)
    """Gauss-Newton iterations per radius (each re-searches the image edges). The fit walks to its optimum in
    many small steps (edges of texture near every sample hold it back), so 4 stopped short: 12 tuning runs
    (``benchmarks/edge_polish.py --start fine_3dgs``), with the two settings below, from 1.59 to 1.42 x the
    manual baseline (geometric mean), the worst from 3.62 to 2.15 x; 6 s -> 19 s a fit."""
    tukey_c_px: float = Field(2.0, gt=0)
    """Tukey's constant at the first radius (scaled with the radius after)."""
    search_step_px: float = Field(0.25, gt=0, le=2.0)
    """Step of the search along the normal (the peak is refined between steps)."""
    interpolation: Literal["linear", "cubic", "lanczos"] = "lanczos"
    """How the photo gradients are sampled between pixel centres along the normals. Linear interpolation
    makes every profile piecewise linear with its kinks on the pixel grid, so the refined peak sticks to the
    grid ("pixel locking": up to 0.4 px off on a clean edge, a few hundredths with cubic or Lanczos) and the
    fit slides along it without its cost changing. Chosen on the 14 tuning runs (zoo 0, 2, 5, 6, 7, 9, 11,
    14, 19, 23, 31, 35, 43, 47; ``benchmarks/edge_polish.py``): with the survey's true cameras, started at
    the truth, the fit's own drift 0.202 -> 0.157 px mean (better on all 14); from each run's 3DGS result with
    its SfM cameras, fine / manual geometric mean 1.53 -> 1.43 over the 12 non-facade runs, within 1.5x on
    6 -> 9. A Lanczos fit takes about 1.5x as long as a linear one."""
    min_gradient: float = Field(0.01, ge=0)
    """Weakest image gradient taken for an edge, in grey levels (0-1) per pixel."""
    peak_ratio: float = Field(0.5, gt=0, le=1)
    """The image edge taken along a sample's normal: the gradient peak nearest the projected sample among
    those at least this share of the strongest within the radius (1: the strongest, as before)."""
    min_cos: float = Field(0.8, ge=0, le=1)
    """An image gradient counts when its component along the edge normal is at least this share of it."""
    blur_sigma_px: float = Field(0.0, ge=0)
    """Gaussian smoothing of the photos before the gradients (0: the Sobel operator's own). Smoothing merges
    a line with a parallel one a pixel or two away (a slab edge and its shadow): started at the truth, 1 px
    let the fit drift to 2.9 / 3.6 x the manual baseline on tuning zoo 5 / 9, none to 1.6 / 3.0 x."""
    feature_angle_deg: float = Field(30.0, gt=0, lt=180)
    """Dihedral angle above which a mesh edge is a feature edge."""
    samples_per_diagonal: float = Field(400.0, gt=1)
    """Edge samples per building diagonal of edge length."""
    max_samples: int = Field(20000, ge=100)
    """At most this many edge samples (spacing grows to fit)."""
    occlusion_tolerance: float = Field(0.01, ge=0)
    """Relative depth tolerance of the BIM's own hidden-line test (as the overlays draw it)."""
    window_px: int = Field(1, ge=0)
    """Half-window of that test (pixels)."""
    require_image_edge: bool = False
    """Measure only samples where the BIM draws a line at the pose (see ``probe_px``); False: every unhidden one.
    Off: on the tuning runs it drifted further from the truth (zoo 9: 0.42 px against 0.35 px; zoo 0: 0.34
    against 0.28 px, started at the truth) and ended worse from the 3DGS result (zoo 0 0.45 against 0.33 px)."""
    probe_px: float = Field(1.5, gt=0)
    """An edge sample draws a line when the BIM differs this far (px) to either side along its normal:
    background on one side, a depth jump or a crease."""
    depth_occlusion_tolerance: float = Field(0.05, ge=0)
    """A sample is occluded when the dense depth puts a surface this much (relative) in front of it."""
    require_depth_support: bool = False
    """Measure only samples where the dense depth near the sample's pixel (``support_window_px``) puts a
    surface at the sample's depth (``support_tolerance``): edges of unbuilt floors, foundations and parts
    the cloud never saw draw no line in the photos. Off: on the seven tuning runs (``benchmarks/edge_polish.py
    --config '{"require_depth_support": true}'``, fine px after the polish, without -> with) it helped zoo 0
    (0.331 -> 0.312) and zoo 9 (0.354 -> 0.340) and hurt zoo 1 (0.240 -> 0.296), generator seed 0
    (0.226 -> 0.253) and the demo (0.211 -> 0.242): the samples it drops steer as often as they bias."""
    support_tolerance: float = Field(0.03, ge=0)
    """Relative depth agreement that counts as support."""
    support_window_px: int = Field(2, ge=0)
    """Half-window (pixels) searched for that support."""


class TrainConfig(StageConfig):
    """One 3DGS alignment phase (coarse or fine)."""

    n_points: int = Field(500_000, ge=100)
    """P: points sampled on the BIM for the Gaussian means."""
    iterations: int = Field(500, ge=1)
    """Optimisation steps."""
    views_per_step: int = Field(20, ge=1)
    """K: views whose mean loss is taken per step."""
    lr_start: float = Field(1e-1, gt=0)
    """Sim(3) learning rate at step 0 (after warm-up)."""
    lr_end: float = Field(1e-2, gt=0)
    """Sim(3) learning rate at the last step (exponential decay)."""
    mask: Literal["M0", "M1", "M3", "none"] = "M0"
    """Mask multiplied into the losses."""
    image_scale: float = Field(1.0, gt=0, le=1)
    """Render resolution as a fraction of the working size (the photos capped at ``max_long_side``)."""
    max_long_side: int | None = Field(1024, ge=16)
    """Pixel budget: the photos are decoded straight to this long side (px) before ``image_scale``; None: full size."""
    max_views: int = Field(60, ge=1)
    """At most this many views are trained on; a larger survey keeps those covering the building cloud (set cover)."""
    leave_out_not_built: bool = False
    """Train (and ICP- and edge-polish) on the BIM without the elements the as-built evidence calls not built at
    the stage's start pose (``progress.stage.not_built_faces``): unbuilt storeys pull the fit off the built
    ones. The verification and the confidence keep the whole BIM. Tuning quick runs, both stages on, fine px
    off -> on (`benchmarks/accuracy.py --zoo-seeds N --reuse --realign` with it set): zoo 6 (two unbuilt
    storeys) 0.72 -> 0.32 (manual 0.33; off, the fine stage shrank the BIM 10.6 % towards the built part and
    its result was discarded), zoo 11 (one unbuilt storey) 0.30 -> 0.27; zoo 0 and 1 (all built) unchanged
    (below ``min_area_fraction`` nothing is left out; without that guard 0.33 -> 0.35 and 0.27 -> 0.33). Off
    by default: at the initial poses of the validation split it would leave out built elements on three
    of the five sites where it acts (1004 65 of 85, 1008 41 of 41, 1006 a 10 % element), where the quick
    dense cloud has holes (textureless slabs, foundations) that read as not built."""
    lambda_dssim: float = Field(0.2, ge=0, le=1)
    """Weight of D-SSIM inside the RGB loss."""
    lambda_rgb: float = Field(1.0, ge=0)
    """Weight of the RGB loss."""
    lambda_depth: float = Field(0.1, ge=0)
    """Weight of the inverse-depth L1 loss."""
    sh_degree: int = Field(0, ge=0, le=3)
    """Spherical-harmonics degree of the Gaussian colours."""
    seed: int = Field(0, ge=0)
    """Seed of the view sampler and of the point sampling."""
    warmup_steps: int = Field(20, ge=0)
    """Sim(3) learning rate ramps up linearly over these steps while the colours settle."""
    color_lr: float = Field(0.05, ge=0)
    """Adam learning rate of the Gaussian colours (RGB units)."""
    learn_geometry: bool = False
    """Also learn per-Gaussian opacity, scale and rotation (they grow to hide misalignment)."""
    opacity_lr: float = Field(0.05, ge=0)
    """Adam learning rate of opacity logits when learn_geometry."""
    shape_lr: float = Field(0.005, ge=0)
    """Adam learning rate of log-scales and quaternions when learn_geometry."""
    sigma_factor: float = Field(0.5, gt=0)
    """Initial Gaussian sigma as a multiple of the local sample spacing."""
    flatness: float = Field(0.1, gt=0, le=1)
    """Normal-axis sigma as a fraction of the in-plane sigma (flat disks on the surface)."""
    opacity_init: float = Field(0.95, gt=0, lt=1)
    """Initial Gaussian opacity."""
    composite: Literal["photo", "black"] = "photo"
    """Background the render is composited over: the photo itself (unbiased) or black (paper)."""
    lambda_silhouette: float = Field(30.0, ge=0)
    """Weight of the calibrated silhouette term (mesh mask at the current pose vs the target mask)."""
    silhouette_with_projected_masks: float | None = Field(None, ge=0)
    """Silhouette weight used instead of ``lambda_silhouette`` when the mask comes from a no-weights
    geometric segmenter (projected cloud or surface), whose outline is only as exact as the building
    cloud and its closing (None: no change)."""
    calibrate_depth: bool = True
    """Take the depth residual's value from the mesh's own inverse depth at the current pose (unbiased)."""
    silhouette_band: float = Field(4.0, ge=0)
    """Half-width, in projected Gaussian sigmas, of the band about the mesh's own silhouette left out of
    the photometric and depth terms (0: keep it)."""
    icp_polish: bool = False
    """After this phase, ICP with scale against the building cloud from its result, kept when it stays within
    the limits below; the pure 3DGS matrix is kept as stage '<phase>_3dgs' (beyond the paper)."""
    icp_polish_max_deg: float = Field(3.0, ge=0, le=180)
    """Largest rotation the ICP polish may apply."""
    icp_polish_max_scale: float = Field(0.05, ge=0)
    """Largest relative scale change the ICP polish may apply."""
    edge_polish: bool = False
    """After this phase (and its ICP polish), fit the BIM's visible feature edges to the photos' gradients
    (``align/edge_fit.py``, mask-free); kept when it lowers its own robust cost, stays within the limits
    below and verifies no worse than ``edge_polish_verify_tolerance``; the 3DGS matrix is kept as stage '<phase>_3dgs' (beyond the paper)."""
    edge_polish_max_deg: float = Field(1.0, ge=0, le=180)
    """Largest rotation the edge polish may apply."""
    edge_polish_max_scale: float = Field(0.02, ge=0)
    """Largest relative scale change the edge polish may apply."""
    edge_split_check: bool = False
    """After an applied edge polish, fit the even and the odd views apart from its result and record how far
    they disagree; the sub-pixel check then lets that referee the refine shift (``verify.max_edge_split``).
    Costs about as long again as the polish (14-22 s on the tuning runs, loaded cores)."""
    edge_polish_verify_tolerance: float | None = Field(None, ge=0)
    """The edge polish is rejected when its result verifies more than this below its start; None (the
    default): ``keep_tolerance``, the verification's own resolution, which every stage's result is held to.
    It was 0.01 until the tuning runs showed that finer than the verification can tell: on zoo 1 the polish
    verified 0.028 below its start and was rejected, yet it took the fine result from 0.69 px to 0.24 px
    (manual 0.55 px); on zoo 0 and 9 it verified 0.002 and 0.005 below and took 0.69 -> 0.33 px and
    0.46 -> 0.35 px. The masked verification reads the masks whose clutter biases the 3DGS stage; the
    polish's own evidence (its robust edge cost, the limits above, the split check) is mask-free."""
    edge_fit: EdgeFitConfig = Field(default_factory=EdgeFitConfig)
    """The edge fit's settings."""
    pyramid_levels: int = Field(1, ge=1)
    """Image pyramid levels (each halves the resolution; coarsest first, equal step shares)."""
    early_stop_window: int = Field(25, ge=0)
    """Steps between convergence checks (0: never stop early)."""
    early_stop_tol: float = Field(1e-4, ge=0)
    """Stop when the building's bounding sphere moved less than this (in radii) over a window."""
    max_restarts: int = Field(2, ge=0)
    """Restarts from another seed at half the learning rate after a divergence."""
    max_scale_change: float = Field(2.0, gt=1)
    """Divergence: the phase changed the scale by more than this factor."""
    blowup_factor: float = Field(5.0, gt=1)
    """Divergence: the smoothed loss exceeded this multiple of its early value."""
    history_points: int = Field(500, ge=2)
    """At most about this many history entries are kept per phase."""
    keep_if_not_worse: bool = True
    """Keep the phase's result only if it verifies as well as its start (within ``keep_tolerance``); else hand on the start."""
    keep_tolerance: float = Field(0.05, ge=0.0)
    """A result verifying at most this much worse than its start is kept: the verification cannot tell poses
    that close apart (2 deg of yaw cost 0.03-0.05 of score on the calibration seeds, a sub-pixel refinement
    less), and the photometric stages see finer than it."""
    retry_sunk_without_not_built: bool = True
    """When the kept result sank the BIM into the ground (more of it below the as-built ground than at its start,
    by ``verify.underground_margin``), refine that start again without the elements read not built there."""
    retry_worse_without_not_built: bool = True
    """When the result verified worse than its start (the start handed on), refine that start again without the
    elements read not built there: BIM storeys or parts not standing yet pull the photometric fit off the built
    ones without always sinking them, shrinking the BIM by a few per cent or moving it sideways (tuning zoo 23, 35)."""
    multi_start_margin: float = Field(0.05, ge=0)
    """Coarse: when the initial candidates' verification margin is below this, start from the best few."""
    multi_start_top: int = Field(3, ge=1)
    """Coarse: how many of the best distinct initial candidates a multi-start runs from."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {
        "init": {"n_samples": 10000},
        "icp": {},
        # measured on 2 loaded CPU cores, seed 0, GT cameras, 8 deg / 8 % / 0.4 m start (6.6 px):
        # coarse 150 x 0.33 s -> 1.3 px, fine 150 x 0.56 s -> 0.65 px. Fine K = 2: one view per step
        # leaves the scale-about-the-camera ambiguity (the paper's K = 1 relies on 30k steps averaging it).
        # ICP polish: the coarse 3DGS result (1.5-2.1 px on the benchmark seeds) polished by ICP with scale
        # against the building cloud: 0.56-0.67 px in under 2 s, and the fine stage starts from there.
        "coarse": {
            "n_points": 10000,
            "iterations": 150,
            "views_per_step": 4,
            "image_scale": 0.5,
            "lr_start": 1e-1,
            "lr_end": 1e-2,
            "pyramid_levels": 2,
            "icp_polish": True,
        },
        # Fine: with the no-weights M0 (projected building cloud) the silhouette term pulls the BIM onto
        # a mask outline that is a pixel or so off. Measured through the whole pipeline, seeds 0-4:
        # fine 1.68/1.92/1.31/2.26/2.93 px with weight 30, 0.94/0.71/0.74/0.81/0.79 px without. With
        # exact masks the term is what keeps the fine stage at the truth (0.34 px drift without it).
        # 250 steps: from the coarse result (about 2 px) 150 steps were still moving (seed 0, M3: 0.96 px at
        # 150, 0.88 at 300), about 0.2 s a step. Depth weight 3: without the silhouette term the photometric
        # interior alone left 0.4-0.77 px (0.66 px started at the truth, seed 4, even with exact masks);
        # from the polished coarse results, seeds 0/1/2/4: lambda 0.1 -> 0.43/0.38/0.77/0.69 px,
        # 1 -> -/-/0.53/0.48, 3 -> 0.46/0.51/0.25/0.27, 10 -> 0.56 (seed 0).
        "fine": {
            "n_points": 20000,
            "iterations": 250,
            "views_per_step": 2,
            "lr_start": 2e-2,
            "lr_end": 2e-3,
            "mask": "M3",
            "early_stop_window": 10,
            "silhouette_with_projected_masks": 0.0,
            "lambda_depth": 3.0,
            # Edge polish (benchmarks/edge_polish.py on the tuning runs, fine px 3DGS -> polished, manual):
            # zoo 0 0.69 -> 0.33 (0.15), zoo 1 0.69 -> 0.24 (0.55), zoo 9 0.46 -> 0.35 (0.09), generator
            # seed 0 0.48 -> 0.23 (0.28), demo 0.14 -> 0.21 (0.27); 12 s CPU, and the split check as long again.
            "edge_polish": True,
            "edge_split_check": True,
        },
    },
    "default": {
        "init": {},
        "icp": {},
        "coarse": {
            "n_points": 100000,
            "iterations": 500,
            "views_per_step": 8,
            "image_scale": 0.5,
            "pyramid_levels": 2,
            "icp_polish": True,
        },
        "fine": {
            "n_points": 200000,
            "iterations": 1500,
            "views_per_step": 2,
            "lr_start": 1e-2,
            "lr_end": 1e-3,
            "mask": "M3",
            "early_stop_window": 50,
            "silhouette_with_projected_masks": 0.0,
            "lambda_depth": 3.0,
            # Edge polish (benchmarks/edge_polish.py on the tuning runs, fine px 3DGS -> polished, manual):
            # zoo 0 0.69 -> 0.33 (0.15), zoo 1 0.69 -> 0.24 (0.55), zoo 9 0.46 -> 0.35 (0.09), generator
            # seed 0 0.48 -> 0.23 (0.28), demo 0.14 -> 0.21 (0.27); 12 s CPU, and the split check as long again.
            "edge_polish": True,
            "edge_split_check": True,
        },
    },
    "paper": {
        "init": {},
        "icp": {},
        "coarse": {
            "n_points": 500_000,
            "iterations": 500,
            "views_per_step": 20,
            "lr_start": 1e-1,
            "lr_end": 1e-2,
        },
        "fine": {
            "n_points": 500_000,
            "iterations": 30_000,
            "views_per_step": 1,
            "lr_start": 1e-3,
            "lr_end": 1e-4,
            "mask": "M3",
        },
    },
}
