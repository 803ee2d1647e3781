"""Structure from motion with COLMAP (pycolmap): camera poses and a sparse cloud (paper 2.2).

``run_sfm`` feeds COLMAP exactly the images the survey scan accepted (corrupt files never reach
it). Photos are grouped into cameras by EXIF make, model, focal length and size (one COLMAP
camera per group, so a second camera's photos are kept, not dropped); COLMAP reads the EXIF
focal length itself, and our own EXIF reading (or ``default_focal_length_factor``) stands in
where it finds none. GPS positions (EXIF, or the MCAP log's fixes) become pose priors in the
database. Extraction and matching use every core (CPU SIFT: as many threads as
``extraction_memory_gb`` holds, no upsampling of photos larger than ``upsample_max_image_size``)
and the GPU when pycolmap has CUDA. Matching is exhaustive for small surveys; beyond
``exhaustive_max_images`` it is spatial when most photos have GPS, else sequential with
quadratic overlap and retrieval loop closure (``pairs.py``): the pairs grow as N log N, with no
cliff where flight lines meet. After mapping (incremental or
global; the largest model kept), a survey with GPS is registered to metric, gravity-aligned ENU
coordinates (``georef.py``) and the registration written to ``sfm/georef.json``. The model goes
to ``OUT/sfm/`` (``atomic_dir``: only its own files are replaced, only after success), so a failed
run leaves a previous good model in place. The database and mapper scratch live under
``run.work_dir / "sfm"``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bim_align.artifacts import ReconstructionArtifact, SurveyArtifact
from bim_align.errors import InputError, StageError
from bim_align.io.exif import ExifInfo, read_exif
from bim_align.reconstruct.config import SfmConfig
from bim_align.reconstruct.georef import georeference
from bim_align.reconstruct.pairs import bag_of_words, retrieval_pairs, sequence_pairs, write_pair_list
from bim_align.run_folder import RunFolder, atomic_dir, scratch_dir

MIN_IMAGES = 3
"""Fewer usable photos cannot give a reconstruction worth aligning to (two views fix no scale chain)."""
SFM_SCRATCH = (
    "database.db",
    "database.db-journal",
    "database.db-wal",
    "database.db-shm",
    "models",
    "pairs.txt",
)
"""What SfM writes into ``work/sfm/`` (cleared before each run; other files there are left alone)."""
GEOREF_FILE = "georef.json"
"""The GPS registration inside ``OUT/sfm/`` (present only when the model was registered)."""
MIN_GPS_FRACTION = 0.5
"""Spatial matching needs GPS on at least this fraction of the photos (the rest would go unmatched)."""
MCAP_MAX_GAP_S = 2.0
"""An MCAP photo takes a GPS position only when fixes bracket it this closely (no extrapolation)."""

LatLonAlt = tuple[float, float, float]


@dataclass
class CameraGroup:
    """Photos that share one COLMAP camera: same EXIF make/model/focal length and the same size."""

    key: str
    names: list[str]
    focal_px: float | None
    """Our EXIF focal length (pixels), used where COLMAP's own reading finds none."""
    size: tuple[int, int] = (0, 0)
    """(width, height) of its photos."""


def camera_groups(
    survey: SurveyArtifact, exif: dict[str, ExifInfo], single_camera: bool = False
) -> list[CameraGroup]:
    """The survey's photos grouped by camera, largest group first.

    Without EXIF a photo is grouped by its size alone (one drone camera, a common case); with
    ``single_camera`` every photo of one size shares one camera whatever its EXIF says.
    """
    groups: dict[str, CameraGroup] = {}
    for r in survey.images:
        e = exif.get(r.name)
        focal = (e.focal_px * r.width / e.width) if e and e.focal_px and e.width else r.focal_px
        camera = None if single_camera or e is None else e.camera
        f_key = "" if single_camera or not focal else f"-{focal:.1f}px"
        key = f"{camera or 'unknown'}{f_key}-{r.width}x{r.height}"
        g = groups.setdefault(key, CameraGroup(key, [], focal, (r.width, r.height)))
        g.names.append(r.name)
    return sorted(groups.values(), key=lambda g: (-len(g.names), g.key))


def gps_positions(survey: SurveyArtifact, exif: dict[str, ExifInfo]) -> tuple[dict[str, LatLonAlt], str]:
    """Per photo (lat, lon, alt) and where they came from ('exif', 'mcap' or '')."""
    out: dict[str, LatLonAlt] = {}
    for r in survey.images:
        g = exif[r.name].gps if r.name in exif else None
        if g is not None:
            out[r.name] = (g.latitude, g.longitude, g.altitude)
    if out:
        return out, "exif"
    fixes = sorted(survey.gps, key=lambda f: f.t)
    if len(fixes) >= 2:
        t = np.array([f.t for f in fixes])
        lla = np.array([[f.latitude, f.longitude, f.altitude] for f in fixes])
        for r in survey.images:
            if r.timestamp is None:
                continue
            k = int(np.searchsorted(t, r.timestamp))
            lo, hi = max(k - 1, 0), min(k, len(t) - 1)
            if (
                t[lo] - MCAP_MAX_GAP_S <= r.timestamp <= t[hi] + MCAP_MAX_GAP_S
                and t[hi] - t[lo] <= 2 * MCAP_MAX_GAP_S
            ):
                out[r.name] = tuple(float(np.interp(r.timestamp, t, lla[:, c])) for c in range(3))  # type: ignore[assignment]
    return out, ("mcap" if out else "")


def _threads(cfg: SfmConfig) -> int:
    if cfg.num_threads > 0:
        return cfg.num_threads
    try:
        return max(len(os.sched_getaffinity(0)), 1)  # the cores this process may use, not the machine's
    except AttributeError:  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)


def _use_gpu(cfg: SfmConfig) -> bool:
    import pycolmap

    if cfg.device == "cuda" and not pycolmap.has_cuda:
        raise InputError(
            "sfm.device is 'cuda' but the installed pycolmap has no CUDA; install the CUDA build "
            "(pip install -e '.[cuda]') or set sfm.device to 'auto' or 'cpu'"
        )
    return cfg.device == "cuda" or (cfg.device == "auto" and bool(pycolmap.has_cuda))


SIFT_BYTES_PER_PIXEL = 70
"""CPU SIFT's scale space per pixel of its first octave (float32 Gaussians, DoGs, gradients: about 17 planes)."""


def extraction_plan(size: tuple[int, int], cfg: SfmConfig, gpu: bool) -> tuple[int, int]:
    """(SIFT first octave, extraction threads) for photos of ``size`` (width, height).

    Upsampling (octave -1) only for small working images; on the CPU as many threads as cores
    while their scale spaces fit ``cfg.extraction_memory_gb``.
    """
    long_side = min(max(size), cfg.max_image_size)
    octave = -1 if long_side <= cfg.upsample_max_image_size else 0
    threads = _threads(cfg)
    if not gpu:
        scale = long_side / max(max(size), 1)
        per_thread = SIFT_BYTES_PER_PIXEL * size[0] * size[1] * scale**2 * (4.0 if octave < 0 else 1.0)
        threads = max(1, min(threads, int(cfg.extraction_memory_gb * 1e9 // per_thread)))
    return octave, threads


def _extract(db: Path, image_dir: Path, groups: list[CameraGroup], cfg: SfmConfig, gpu: bool) -> list[dict]:
    """One extraction per camera group (one COLMAP camera each); the cameras' focal priors filled in."""
    import pycolmap

    device = pycolmap.Device.cuda if gpu else pycolmap.Device.cpu
    for g in groups:
        octave, threads = extraction_plan(g.size, cfg, gpu)
        extraction = pycolmap.FeatureExtractionOptions(
            num_threads=threads, max_image_size=cfg.max_image_size, use_gpu=gpu
        )
        extraction.sift.max_num_features = cfg.max_num_features
        extraction.sift.first_octave = octave
        reader = pycolmap.ImageReaderOptions(
            camera_model=cfg.camera_model, default_focal_length_factor=cfg.default_focal_length_factor
        )
        pycolmap.extract_features(
            str(db),
            str(image_dir),
            image_names=g.names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=device,
        )
    out = []
    database = pycolmap.Database.open(str(db))
    try:
        by_name = {im.name: im for im in database.read_all_images()}
        for g in groups:
            cam = database.read_camera(by_name[g.names[0]].camera_id)
            source = "exif (colmap)" if cam.has_prior_focal_length else "default"
            if not cam.has_prior_focal_length and g.focal_px:
                # COLMAP's reader found no focal length our EXIF reading has (e.g. focal-plane tags).
                params = np.array(cam.params, np.float64)
                params[list(cam.focal_length_idxs())] = g.focal_px
                cam.params = params
                cam.has_prior_focal_length = True
                database.update_camera(cam)
                source = "exif"
            octave, threads = extraction_plan(g.size, cfg, gpu)
            out.append(
                {
                    "camera_id": int(cam.camera_id),
                    "key": g.key,
                    "images": len(g.names),
                    "focal_px": round(float(cam.mean_focal_length()), 2),
                    "focal_source": source,
                    "sift_first_octave": octave,
                    "extraction_threads": threads,
                }
            )
    finally:
        database.close()
    return out


def _write_pose_priors(db: Path, gps: dict[str, LatLonAlt], sigma_m: float) -> int:
    """WGS84 position priors for the photos COLMAP's reader gave none (MCAP fixes, EXIF it missed);
    returns how many were written."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    written = 0
    try:
        have = {(p.corr_data_id.sensor_id.id, p.corr_data_id.id) for p in database.read_all_pose_priors()}
        for im in database.read_all_images():
            if im.name not in gps or (im.data_id.sensor_id.id, im.data_id.id) in have:
                continue
            prior = pycolmap.PosePrior(
                position=np.array(gps[im.name], np.float64),
                coordinate_system=pycolmap.PosePriorCoordinateSystem.WGS84,
                position_covariance=np.eye(3) * sigma_m**2,
            )
            prior.corr_data_id = im.data_id
            database.write_pose_prior(prior)
            written += 1
    finally:
        database.close()
    return written


def _sequence_order(survey: SurveyArtifact, exif: dict[str, ExifInfo]) -> list[str]:
    """Capture order: MCAP/EXIF timestamps when every photo has one, else the names (as COLMAP sorts)."""
    names = [r.name for r in survey.images]
    t = {
        r.name: r.timestamp
        if r.timestamp is not None
        else (exif[r.name].timestamp if r.name in exif else None)
        for r in survey.images
    }
    if all(v is not None for v in t.values()) and len(set(t.values())) == len(t):
        return sorted(names, key=lambda n: (t[n], n))
    return sorted(names)


def _sequential_pairs(db: Path, order: list[str], cfg: SfmConfig, path: Path) -> int:
    """Write the sequence + retrieval pair list of ``order`` to ``path``; the number of pairs."""
    import pycolmap

    database = pycolmap.Database.open(str(db))
    try:
        ids = {im.name: im.image_id for im in database.read_all_images()}
        desc = [database.read_descriptors(ids[n]).data for n in order]
    finally:
        database.close()
    pairs = sequence_pairs(len(order), cfg.sequential_overlap)
    if cfg.retrieval_neighbors:
        pairs |= retrieval_pairs(
            bag_of_words(desc, seed=cfg.random_seed),
            cfg.retrieval_neighbors,
            min_gap=cfg.sequential_overlap + 1,
        )
    return write_pair_list(path, order, pairs)


def choose_matcher(n_images: int, n_gps: int, cfg: SfmConfig) -> str:
    """The matcher ``cfg.matcher`` means for a survey of ``n_images`` photos, ``n_gps`` of them with GPS."""
    if cfg.matcher != "auto":
        return cfg.matcher
    if n_images <= cfg.exhaustive_max_images:
        return "exhaustive"
    return "spatial" if n_gps >= MIN_GPS_FRACTION * n_images else "sequential"


def _match(db: Path, order: list[str], n_gps: int, cfg: SfmConfig, gpu: bool, work: Path) -> dict[str, Any]:
    """Run the matcher chosen by ``cfg.matcher``; return its name and how many pairs it looked at."""
    import pycolmap

    matching = pycolmap.FeatureMatchingOptions(num_threads=_threads(cfg), use_gpu=gpu)
    device = pycolmap.Device.cuda if gpu else pycolmap.Device.cpu
    n = len(order)
    kind = choose_matcher(n, n_gps, cfg)
    info: dict[str, Any] = {"matcher": kind}
    if kind == "exhaustive":
        pycolmap.match_exhaustive(str(db), matching_options=matching, device=device)
        info["pairs"] = n * (n - 1) // 2
    elif kind == "spatial":
        if n_gps < 2:
            raise InputError(
                f"sfm.matcher='spatial' needs GPS positions (EXIF or MCAP fixes); {n_gps} of {n} "
                "photos have one: use matcher='sequential' or 'auto'"
            )
        pairing = pycolmap.SpatialPairingOptions(
            max_num_neighbors=cfg.spatial_neighbors,
            max_distance=cfg.spatial_max_distance_m,
            ignore_z=False,
            num_threads=_threads(cfg),
        )
        pycolmap.match_spatial(str(db), matching_options=matching, pairing_options=pairing, device=device)
    elif (
        kind == "sequential"
        and not cfg.vocab_tree_path
        and not any(any(c.isspace() for c in m) for m in order)
    ):
        pair_file = work / "pairs.txt"
        info["pairs"] = _sequential_pairs(db, order, cfg, pair_file)
        pycolmap.match_image_pairs(
            str(db),
            matching_options=matching,
            pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(pair_file)),
            device=device,
        )
    elif kind == "sequential":
        # COLMAP's own sequence (name order): with a vocabulary tree, or for names a pair list cannot hold.
        vocab = cfg.vocab_tree_path
        pairing = pycolmap.SequentialPairingOptions(
            overlap=cfg.sequential_overlap, loop_detection=bool(vocab), num_threads=_threads(cfg)
        )
        if vocab:
            pairing.vocab_tree_path = vocab
        pycolmap.match_sequential(str(db), matching_options=matching, pairing_options=pairing, device=device)
    elif kind == "vocabtree":
        if not cfg.vocab_tree_path or not Path(cfg.vocab_tree_path).is_file():
            raise InputError(
                f"sfm.matcher='vocabtree' needs sfm.vocab_tree_path to name a COLMAP vocabulary "
                f"tree file (got {cfg.vocab_tree_path!r}); download one or use matcher='sequential'"
            )
        pairing = pycolmap.VocabTreePairingOptions(
            vocab_tree_path=cfg.vocab_tree_path, num_threads=_threads(cfg)
        )
        pycolmap.match_vocabtree(str(db), matching_options=matching, pairing_options=pairing, device=device)
    else:  # pragma: no cover - the config Literal forbids it
        raise InputError(f"unknown sfm.matcher {cfg.matcher!r}")
    return info


def resolve_mapper(cfg: SfmConfig, n_images: int | None) -> str:
    """'incremental' or 'global' for a survey of ``n_images`` (None: not known yet; 'auto' -> incremental)."""
    if cfg.mapper != "auto":
        return cfg.mapper
    return "global" if n_images is not None and n_images >= cfg.global_mapper_min_images else "incremental"


def mapping_options(
    cfg: SfmConfig, overrides: dict[str, Any] | None = None, mapper: str | None = None
) -> tuple[Callable[..., Any], Any]:
    """COLMAP's mapping function and its options for ``cfg`` (``overrides``: option fields set after;
    ``mapper``: 'incremental' or 'global', default ``resolve_mapper(cfg, None)``).

    The one place the mapper is configured: the SfM stage and ``benchmarks/sfm_mapping.py`` both call it.
    """
    import pycolmap

    mapper = mapper or resolve_mapper(cfg, None)
    if mapper == "global":
        opts = pycolmap.GlobalPipelineOptions(num_threads=_threads(cfg), random_seed=cfg.random_seed)
        opts.mapper.bundle_adjustment.refine_principal_point = cfg.refine_principal_point
        fn = pycolmap.global_mapping
    else:
        opts = pycolmap.IncrementalPipelineOptions(num_threads=_threads(cfg), random_seed=cfg.random_seed)
        opts.ba_refine_principal_point = cfg.refine_principal_point
        fn = pycolmap.incremental_mapping
    for key, value in {**cfg.mapper_options, **(overrides or {})}.items():
        if not hasattr(opts, key):
            raise InputError(f"sfm.mapper_options: {type(opts).__name__} has no option {key!r}")
        setattr(opts, key, value)
    return fn, opts


def _largest(recs: dict[int, Any]) -> int:
    return max((r.num_reg_images() for r in recs.values()), default=0)


def _map(
    db: Path, image_dir: Path, out: Path, cfg: SfmConfig, n_images: int
) -> tuple[dict[int, Any], dict[str, Any]]:
    """COLMAP's models of the database, and how they were mapped (mapper, fallback)."""
    mapper = resolve_mapper(cfg, n_images)
    (out / mapper).mkdir(parents=True, exist_ok=True)
    fn, opts = mapping_options(cfg, mapper=mapper)
    recs = fn(str(db), str(image_dir), str(out / mapper), options=opts)
    info: dict[str, Any] = {"mapper": mapper}
    if (
        cfg.mapper == "auto"
        and mapper == "global"
        and _largest(recs) < cfg.global_mapper_min_registered * n_images
    ):
        fn, opts = mapping_options(cfg, mapper="incremental")
        (out / "incremental").mkdir(parents=True, exist_ok=True)
        inc = fn(str(db), str(image_dir), str(out / "incremental"), options=opts)
        info["fallback"] = {"global_registered": _largest(recs), "incremental_registered": _largest(inc)}
        if _largest(inc) > _largest(recs):
            recs, info["mapper"] = inc, "incremental"
    return recs, info


def _georeference(rec: Any, gps: dict[str, LatLonAlt], source: str, cfg: SfmConfig) -> dict[str, Any] | None:
    """Register ``rec`` in place to ENU from ``gps``; the record for georef.json, or the reason it was not."""
    import pycolmap

    centres = {
        img.name: np.asarray(img.projection_center(), np.float64)
        for img in rec.images.values()
        if img.has_pose
    }
    geo, why = georeference(
        centres, gps, inlier_m=cfg.gps_accuracy_m, min_cameras=cfg.min_gps_cameras, seed=cfg.random_seed
    )
    if geo is None:
        return {"registered": False, "source": source, "reason": why}
    T = geo.sfm_to_enu
    rec.transform(pycolmap.Sim3d(geo.scale, pycolmap.Rotation3d(T[:3, :3] / geo.scale), T[:3, 3]))
    return {"registered": True, "source": source, "gps_accuracy_m": cfg.gps_accuracy_m, **geo.to_json()}


def sfm_summary(rec: Any) -> dict[str, float]:
    return {
        "registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "mean_track_length": float(rec.compute_mean_track_length()),
    }


def run_sfm(survey: SurveyArtifact, cfg: SfmConfig, run: RunFolder) -> ReconstructionArtifact:
    """SIFT + matching + mapping on the survey's usable images (+ the GPS registration); writes ``OUT/sfm/``.

    Raises ``InputError`` for fewer than 3 usable images and ``StageError`` when COLMAP registers
    nothing or fewer than ``cfg.min_registered_fraction`` of the images.
    """
    t0 = time.perf_counter()
    names = [r.name for r in survey.images]
    image_dir = Path(survey.image_dir)
    if len(names) < MIN_IMAGES:
        raise InputError(
            f"survey {image_dir} has {len(names)} usable image(s); SfM needs at least {MIN_IMAGES}"
        )
    missing = [n for n in names if not (image_dir / n).is_file()]
    if missing:
        raise InputError(
            f"survey {image_dir} lists images that are not in the folder: {missing[:5]}; rescan it"
        )

    gpu = _use_gpu(cfg)
    mapping_options(cfg, mapper=resolve_mapper(cfg, len(names)))  # a misspelt option fails before extraction
    exif = {n: read_exif(image_dir / n) for n in names}
    groups = camera_groups(survey, exif, cfg.single_camera)
    gps, gps_source = gps_positions(survey, exif)
    times: dict[str, float] = {}
    # A stale database would mix in another run's images: the scratch starts without our old entries
    # (anything else in work/sfm/ is someone's and stays).
    with scratch_dir(run.work_dir / "sfm", SFM_SCRATCH) as work:
        db = work / "database.db"
        t = time.perf_counter()
        cameras = _extract(db, image_dir, groups, cfg, gpu)
        priors_written = _write_pose_priors(db, gps, cfg.gps_accuracy_m) if gps else 0
        times["extract_s"] = time.perf_counter() - t
        t = time.perf_counter()
        match = _match(db, _sequence_order(survey, exif), len(gps), cfg, gpu, work)
        times["match_s"] = time.perf_counter() - t
        t = time.perf_counter()
        recs, mapped = _map(db, image_dir, work / "models", cfg, len(names))
        times["map_s"] = time.perf_counter() - t

    if not recs:
        raise StageError(
            f"SfM registered no image of survey {image_dir} ({len(names)} images): the photos share "
            "too few features; check overlap (10-15 degrees between views) and texture"
        )
    rec = max(recs.values(), key=lambda r: r.num_reg_images())
    stats = sfm_summary(rec)
    registered_names = {img.name for img in rec.images.values() if img.has_pose}
    unregistered = [n for n in names if n not in registered_names]
    fraction = stats["registered"] / len(names)
    if fraction < cfg.min_registered_fraction:
        raise StageError(
            f"SfM registered {stats['registered']} of {len(names)} images of survey {image_dir} "
            f"({fraction:.0%} < min_registered_fraction {cfg.min_registered_fraction:.0%}); "
            f"unregistered: {unregistered[:10]}. Add overlapping photos or check the survey"
        )

    georef = _georeference(rec, gps, gps_source, cfg) if gps and cfg.georeference else None
    with atomic_dir(run.sfm_dir) as tmp:
        rec.write_binary(str(tmp))
        if georef and georef["registered"]:
            (tmp / GEOREF_FILE).write_text(json.dumps(georef, indent=2))
    art = ReconstructionArtifact(
        run_dir=str(run.root),
        registered=stats["registered"],
        total=len(names),
        points=stats["points"],
        mean_reprojection_error_px=stats["mean_reprojection_error_px"],
        mean_track_length=stats["mean_track_length"],
        unregistered=unregistered,
    )
    for key in ("cameras", "images", "points3D"):
        art.add_file(key, run.sfm_dir / f"{key}.bin")
    if georef and georef["registered"]:
        art.add_file("georef", run.sfm_dir / GEOREF_FILE)
    art.summary = {
        **stats,
        "total": len(names),
        **match,
        **mapped,
        "models": len(recs),
        "device": "cuda" if gpu else "cpu",
        "threads": _threads(cfg),
        "cameras": cameras,
        "focal_prior": any(c["focal_source"] != "default" for c in cameras),
        "gps": {"source": gps_source, "images": len(gps), "priors_written": priors_written},
        "georef": _georef_summary(georef),
        **{k: round(v, 3) for k, v in times.items()},
    }
    art.wall_s = time.perf_counter() - t0
    return art


def _georef_summary(georef: dict[str, Any] | None) -> dict[str, Any] | None:
    """The registration's headline numbers (the per-camera residuals stay in georef.json)."""
    if georef is None or not georef["registered"]:
        return georef
    keep = (
        "frame",
        "source",
        "origin",
        "scale_m_per_sfm_unit",
        "n_gps",
        "n_used",
        "rmse_m",
        "median_residual_m",
        "outliers",
    )
    return {"registered": True, **{k: georef[k] for k in keep}}
