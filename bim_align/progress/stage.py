"""Stage ``progress``: per-element status and the survey in the BIM's frame (after ``aligned-bim``).

Reads the run folder's BIM (``bim/``), SfM model, dense and building clouds and the final
alignment; writes ``progress/`` (elements.json, elements.csv, progress.ifc for IFC inputs) and
``bim_frame/`` (asbuilt.laz/.ply, building.ply, the COLMAP model and transform.json). Each folder
is swapped in whole, so a failure leaves the previous outputs in place.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from bim_align.align import sim3
from bim_align.align.alignment_file import confidence_of, read_alignment
from bim_align.align.sampling import face_areas_normals
from bim_align.artifacts import AlignmentArtifact, Artifact, BimArtifact, BuildingCloudArtifact
from bim_align.errors import InputError
from bim_align.geometry import median_spacing
from bim_align.io.bim import IFC_SUFFIXES, ElementMesh, axis_vector, read_bim
from bim_align.io.colmap import read_sparse_model
from bim_align.progress.assess import Assessment, assess_elements
from bim_align.progress.bim_frame import classify_points, write_colmap_in_frame, write_las
from bim_align.progress.config import ProgressConfig
from bim_align.progress.elements import ElementInfo, element_infos
from bim_align.progress.frames import sfm_to_bim
from bim_align.progress.glb import elements_scene, write_elements_glb
from bim_align.progress.ifc_progress import MapConversion, write_progress_ifc
from bim_align.progress.records import status_counts, write_elements_csv, write_elements_json
from bim_align.progress.visibility import DepthLookup
from bim_align.reconstruct.dense import read_ply_points, write_ply
from bim_align.run_folder import RunFolder, atomic_dir


def survey_date(run: RunFolder) -> str:
    """ISO date of the survey: its earliest photo time, else the run's start, else today (UTC)."""
    stamps: list[float] = []
    if run.survey_json.is_file():
        data = json.loads(run.survey_json.read_text())
        stamps = [float(i["timestamp"]) for i in data.get("images", []) if i.get("timestamp") is not None]
    if stamps:
        return datetime.fromtimestamp(min(stamps), tz=UTC).date().isoformat()
    started = run.read_log().get("started")
    if started:
        try:
            return datetime.fromisoformat(str(started)).date().isoformat()
        except ValueError:
            pass
    return datetime.now(UTC).date().isoformat()


def dense_depth_lookup(depth_dir: Path) -> DepthLookup | None:
    """The dense stage's depth maps (``<image stem>.npy``, SfM units, 0 = none), or None without any."""
    if not depth_dir.is_dir() or not any(depth_dir.glob("*.npy")):
        return None

    def lookup(name: str) -> np.ndarray | None:
        p = depth_dir / f"{Path(name).stem}.npy"
        return np.load(p) if p.is_file() else None

    return lookup


def _require(path: Path, what: str) -> Path:
    if not path.is_file():
        raise InputError(f"{what} {path} is missing: run the stage that writes it first")
    return path


def bim_up(up_axis: str | None, M: np.ndarray, building: BuildingCloudArtifact | None) -> list[float] | None:
    """The BIM's up direction in BIM axes: its declared axis, else the building stage's ground
    normal (SfM frame) turned into the BIM frame by ``M`` (SfM -> BIM); None when neither is known."""
    if up_axis:
        return axis_vector(up_axis).tolist()
    plane = building.ground_plane if building is not None else None
    if not plane:
        return None
    u = M[:3, :3] @ np.asarray(plane[:3], dtype=np.float64)
    return (u / np.linalg.norm(u)).tolist()


def write_bim_frame(
    run: RunFolder,
    M: np.ndarray,
    alpha: float | None,
    units: str,
    cfg: ProgressConfig,
    dense: np.ndarray,
    colors: np.ndarray,
    dense_spacing: float,
    building: BuildingCloudArtifact | None,
    out: Path,
) -> dict:
    """The dense and building clouds and the cameras, moved by ``M`` (SfM -> BIM), into ``out``."""
    bpts, bcol = read_ply_points(run.building_ply) if run.building_ply.is_file() else (np.zeros((0, 3)), None)
    # The building stage's DBSCAN radius is what made a point building; without it, two spacings.
    radius = building.eps if building is not None and building.eps > 0 else 2.0 * dense_spacing
    plane = building.ground_plane if building is not None else None
    cls = classify_points(dense, bpts, radius, plane, 2.0 * dense_spacing)
    dense_b = sim3.apply(M, dense)
    write_ply(out / "asbuilt.ply", dense_b, colors)
    if len(bpts):
        write_ply(out / "building.ply", sim3.apply(M, bpts), bcol)
    files = ["asbuilt.ply"] + (["building.ply"] if len(bpts) else [])
    if cfg.write_las:
        s = sim3.decompose_sim3(M)[0]
        # Resolution in BIM units; without alpha, a ten-thousandth of the cloud's extent.
        res = cfg.las_resolution_cm / alpha if alpha else 1e-4 * float(np.ptp(dense, axis=0).max()) * s
        write_las(out / "asbuilt.laz", dense_b, colors, cls, res)
        files.append("asbuilt.laz")
    n_images = write_colmap_in_frame(run.sfm_dir, out / "sfm", M)
    (out / "transform.json").write_text(
        json.dumps(
            {
                "sfm_to_bim": M.tolist(),
                "bim_to_sfm": sim3.invert_sim3(M).tolist(),
                "units": units,
                "alpha_cm_per_bim_unit": alpha,
            },
            indent=1,
        )
    )
    return {
        "files": files + ["sfm", "transform.json"],
        "n_points": len(dense),
        "n_building_points": int((cls == 6).sum()),
        "n_ground_points": int((cls == 2).sum()),
        "n_cameras": n_images,
    }


@dataclass
class RunEvidence:
    """What the assessment reads from a run folder, loaded once (a benchmark assesses it under several
    alignments)."""

    mesh: ElementMesh
    infos: list[ElementInfo]
    cameras: list
    dense: np.ndarray
    colors: np.ndarray | None
    cloud: np.ndarray
    """The as-built evidence (``cfg.cloud``: the dense or the building cloud)."""
    spacing: float
    depth: DepthLookup | None


def load_evidence(run: RunFolder, bim: BimArtifact, cfg: ProgressConfig) -> RunEvidence:
    """The run's BIM, registered cameras, as-built cloud and depth maps."""
    mesh = read_bim(bim)
    infos = element_infos(bim)
    if len(infos) != len(mesh.element_ids):
        raise InputError(
            f"bim/elements.json lists {len(infos)} elements but the mesh has "
            f"{len(mesh.element_ids)}: re-run the load-bim stage"
        )
    model = read_sparse_model(run.sfm_dir)
    dense, colors = read_ply_points(_require(run.dense_ply, "dense cloud"))
    cloud = (
        dense if cfg.cloud == "dense" else read_ply_points(_require(run.building_ply, "building cloud"))[0]
    )
    depth = dense_depth_lookup(run.dense_dir / "depth")
    return RunEvidence(
        mesh, infos, list(model.cameras.values()), dense, colors, cloud, median_spacing(cloud), depth
    )


def assess_run(
    ev: RunEvidence,
    bim_to_sfm: np.ndarray,
    alpha_cm_per_unit: float | None,
    cfg: ProgressConfig,
    faces: np.ndarray | None = None,
) -> Assessment:
    """Per-element status of the loaded run under the BIM -> SfM similarity ``bim_to_sfm``; with ``faces``
    (a [F] bool mask), of the BIM made of those faces only (the others neither seen nor occluding)."""
    m = ev.mesh
    keep = slice(None) if faces is None else np.asarray(faces, bool)
    return assess_elements(
        m.vertices,
        m.faces[keep],
        np.asarray(m.face_element)[keep],
        ev.infos,
        bim_to_sfm,
        ev.cameras,
        ev.cloud,
        alpha_cm_per_unit,
        cfg,
        depth=ev.depth,
        cloud_spacing=ev.spacing,
    )


def not_built_faces(
    run: RunFolder,
    bim: BimArtifact,
    bim_to_sfm: np.ndarray,
    max_area_fraction: float = 0.5,
    rounds: int = 3,
    min_area_fraction: float = 0.05,
) -> tuple[np.ndarray, dict]:
    """Faces of the BIM elements the as-built evidence calls ``not_built`` under ``bim_to_sfm`` (visible,
    unsupported by the building cloud, seen through by the depth maps), for the 3DGS stages to leave out:
    unbuilt storeys pull a photometric fit off the built ones. Judged with the progress defaults on the
    building cluster (a crane beside an unbuilt storey is not its support), again on what is left for up
    to ``rounds`` rounds (an unbuilt storey's columns are hidden under its unbuilt slab until the slab is
    gone). Nothing is left out when the elements to drop hold more than ``max_area_fraction`` of the
    BIM's area (a wrong pose calls most of a building unbuilt), nor when they hold less than
    ``min_area_fraction`` (tuning zoo: fully built sites 0 and 1 read 2.3 % and 1.8 % not built, every
    element of it built, and leaving those out cost 0.02 and 0.06 px; the unbuilt storeys of zoo 6 and 11
    are 38 % and 8 %, 95 % of the elements left out truly unbuilt). Returns ([F] bool, a record for the
    stage summary)."""
    cfg = ProgressConfig(n_samples=50_000, cloud="building")
    ev = load_evidence(run, bim, cfg)
    m, T = ev.mesh, np.asarray(bim_to_sfm, np.float64)
    fe = np.asarray(m.face_element, np.int64)
    gone = np.zeros(len(ev.infos), bool)
    drop = np.zeros(len(m.faces), bool)
    per_round = []
    for _ in range(max(1, rounds)):
        res = assess_run(ev, T, bim.alpha_cm_per_bim_unit, cfg, faces=~drop)
        new = np.array([e.status == "not_built" for e in res.elements]) & ~gone
        per_round.append(int(new.sum()))
        if not new.any():
            break
        gone |= new
        drop = (fe >= 0) & gone[np.clip(fe, 0, None)]
    area, _ = face_areas_normals(m.vertices, m.faces)
    share = float(area[drop].sum() / max(area.sum(), 1e-300))
    info = {
        "not_built_elements": int(gone.sum()),
        "per_round": per_round,
        "elements": len(ev.infos),
        "faces": int(drop.sum()),
        "area_fraction": round(share, 4),
    }
    if share > max_area_fraction:
        info["kept_all"] = f"{share:.0%} of the BIM's area read not built (more than {max_area_fraction:.0%})"
        return np.zeros(len(m.faces), bool), info
    if share < min_area_fraction:
        info["kept_all"] = (
            f"{share:.1%} of the BIM's area read not built (less than {min_area_fraction:.0%}: scattered "
            "misreadings, not an unbuilt part)"
        )
        return np.zeros(len(m.faces), bool), info
    return drop, info


def _write_progress_dir(
    run: RunFolder,
    bim: BimArtifact,
    ev: RunEvidence,
    res: Assessment,
    M: np.ndarray,
    up: list[float] | None,
    date: str,
    cfg: ProgressConfig,
    map_conversion: MapConversion | None,
    confidence: dict,
) -> list[dict]:
    """``progress/``: elements.json/.csv, progress.ifc per IFC input, elements.glb; the IFC files' info."""
    mesh, dense, colors = ev.mesh, ev.dense, ev.colors
    alpha = bim.alpha_cm_per_bim_unit
    meta = {
        "survey_date": date,
        "bim_up": up,
        "units": {"bim": bim.units, "alpha_cm_per_bim_unit": alpha, "deviation": res.tolerances.report_unit},
        "tolerances": res.tolerances.as_dict(),
        "sfm_to_bim": M.tolist(),
        "alignment_confidence": confidence,
        "config": cfg.model_dump(mode="json"),
        **res.info,
    }
    ifc_sources = [Path(s) for s in bim.sources if Path(s).suffix.lower() in IFC_SUFFIXES]
    ifc_info: list[dict] = []
    with atomic_dir(run.progress_dir) as tmp:
        write_elements_json(tmp / "elements.json", res.elements, meta)
        write_elements_csv(tmp / "elements.csv", res.elements)
        if cfg.write_ifc:
            for src in ifc_sources:
                name = "progress.ifc" if len(ifc_sources) == 1 else f"progress_{src.stem}.ifc"
                ifc_info.append(
                    {
                        "file": name,
                        **write_progress_ifc(
                            src, tmp / name, res.elements, date, map_conversion, confidence["level"]
                        ),
                    }
                )
        if cfg.write_glb:
            # The as-built building where the building stage found one, else the whole dense cloud.
            pts, pcol = read_ply_points(run.building_ply) if run.building_ply.is_file() else (dense, colors)
            write_elements_glb(
                tmp / "elements.glb",
                elements_scene(
                    mesh.vertices,
                    mesh.faces,
                    mesh.face_element,
                    mesh.element_ids,
                    {e.id: e.status for e in res.elements},
                    sim3.apply(M, pts) if len(pts) else None,
                    pcol,
                    mesh.metres_per_unit,
                    up,
                    cfg.glb_max_points,
                    cfg.seed,
                ),
            )
    return ifc_info


def alignment_confidence(run: RunFolder) -> dict:
    """The final alignment's confidence as the statuses' own caveat: ``level`` high/low/unknown and its reasons.

    A status is only as good as the alignment it was measured under: a facade slid along itself stays
    "supported" (validation zoo 1010, 16 m off, came out all built), so a low alignment makes every status
    provisional, and elements.json, progress.ifc and the report say so."""
    conf = confidence_of(read_alignment(run)) or {}
    level = conf.get("level") if conf.get("level") in ("high", "low") else "unknown"
    reasons = [str(r) for r in conf.get("reasons") or []]
    return {"level": level, "reasons": reasons, "statuses_provisional": level != "high"}


def run_progress(
    run: RunFolder,
    bim: BimArtifact,
    alignment: AlignmentArtifact,
    cfg: ProgressConfig,
    building: BuildingCloudArtifact | None = None,
    map_conversion: MapConversion | None = None,
) -> Artifact:
    """Per-element progress under the final alignment, and the survey in BIM coordinates.

    ``building`` (optional) gives the building stage's ground plane and DBSCAN radius for the LAS
    classes; ``map_conversion`` (optional) georeferences progress.ifc when the survey's GPS is known.
    """
    t0 = time.perf_counter()
    run = run if isinstance(run, RunFolder) else RunFolder(run)
    ev = load_evidence(run, bim, cfg)
    dense, colors, spacing = ev.dense, ev.colors, ev.spacing
    alpha = bim.alpha_cm_per_bim_unit
    t_assess = time.perf_counter()
    res: Assessment = assess_run(ev, np.asarray(alignment.bim_to_sfm, dtype=np.float64), alpha, cfg)
    t_assess = time.perf_counter() - t_assess
    M = sfm_to_bim(alignment)
    date = survey_date(run)
    up = bim_up(bim.up_axis, M, building)
    confidence = alignment_confidence(run)
    ifc_info = _write_progress_dir(run, bim, ev, res, M, up, date, cfg, map_conversion, confidence)
    t_frame = time.perf_counter()
    with atomic_dir(run.bim_frame_dir) as tmp:
        frame_info = write_bim_frame(
            run,
            M,
            alpha,
            bim.units,
            cfg,
            dense,
            colors,
            spacing if cfg.cloud == "dense" else median_spacing(dense),
            building,
            tmp,
        )
    t_frame = time.perf_counter() - t_frame

    art = Artifact(run_dir=str(run.root))
    art.add_file("elements_json", run.progress_dir / "elements.json")
    art.add_file("elements_csv", run.progress_dir / "elements.csv")
    if (run.progress_dir / "elements.glb").is_file():
        art.add_file("elements_glb", run.progress_dir / "elements.glb")
    for item in ifc_info:
        art.add_file(Path(item["file"]).stem, run.progress_dir / item["file"])
    for name in ("asbuilt.laz", "asbuilt.ply", "building.ply", "transform.json"):
        if (run.bim_frame_dir / name).is_file():
            art.add_file(name.replace(".", "_"), run.bim_frame_dir / name)
    art.add_file("cameras_images", run.bim_frame_dir / "sfm" / "images.bin")
    counts = status_counts(res.elements)
    art.summary = {
        "counts": counts,
        "n_elements": len(res.elements),
        "survey_date": date,
        "tolerances": res.tolerances.as_dict(),
        "ifc": ifc_info,
        "bim_frame": frame_info,
        "assess_s": round(t_assess, 3),
        "bim_frame_s": round(t_frame, 3),
        "sfm_to_bim": M.tolist(),
        **res.info,
    }
    art.wall_s = time.perf_counter() - t0
    return art
