"""Check every input cheaply before anything expensive runs: seconds instead of hours after SfM.

``preflight`` reads every photo's header (pixel limit, size and camera groups), the MCAP log's
summary, the correspondences file, the configured model files, and parses the BIM fully (faces,
finite vertices, a plausible building size for its units; truncated IFCs and zip bombs refused).
Each problem is an ``InputError`` naming the input and saying what to do; what is only worth
knowing comes back as ``PreflightReport.warnings``. The BIM parse is kept for the load-bim stage
(``bim_align.io.bim.read_bim_meshes``), so the model is not triangulated twice.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from bim_align.artifacts import SkippedFile
from bim_align.config import PipelineConfig
from bim_align.errors import InputError
from bim_align.io.bim import IFC_SUFFIXES, metres_per_unit, read_bim_meshes
from bim_align.io.config import InputConfig
from bim_align.io.ifc import ElementMesh

# Units a BIM might really be in when its declared unit makes it implausible.
_CANDIDATE_UNITS = ("mm", "cm", "dm", "m", "in", "ft")
_TYPICAL_BUILDING_M = 30.0


class BimCheck(BaseModel):
    """One BIM file as the preflight found it."""

    model_config = ConfigDict(extra="forbid")
    path: str
    units: str
    metres_per_unit: float | None
    n_faces: int
    n_vertices: int
    n_elements: int
    extent: float
    """Largest bounding-box side, in the file's units."""
    extent_m: float | None
    """The same in metres (None when the units are unknown)."""


class PreflightReport(BaseModel):
    """What the preflight checked; ``warnings`` are worth a person's attention but not fatal."""

    model_config = ConfigDict(extra="forbid")
    images: int | None = None
    """Photos whose header could be read (None for an MCAP survey: they are inside the log)."""
    size_groups: list[dict[str, Any]] = Field(default_factory=list)
    """Photos grouped by (width, height, camera), largest first (``bim_align.io.images.size_groups``)."""
    skipped: list[SkippedFile] = Field(default_factory=list)
    """Files of the survey folder that are not usable photos, with the reason."""
    mcap_topics: list[str] = Field(default_factory=list)
    bim: list[BimCheck] = Field(default_factory=list)
    correspondences: int | None = None
    """Annotated correspondences in the correspondences file, when given."""
    warnings: list[str] = Field(default_factory=list)
    wall_s: float = 0.0


def preflight(
    bim: list[str | Path],
    cfg: PipelineConfig,
    *,
    images: str | Path | None = None,
    mcap: str | Path | None = None,
    correspondences: str | Path | None = None,
    mcap_options: dict[str, Any] | None = None,
    min_images: int = 3,
) -> PreflightReport:
    """Check the inputs of one survey run, cheapest first; raise ``InputError`` naming the bad one.

    ``images`` (a folder) or ``mcap`` (a log) may both be None when only the BIM side is checked.
    """
    t0 = time.perf_counter()
    rep = PreflightReport()
    if correspondences is not None:
        _check_correspondences(Path(correspondences), rep)
    if images is not None:
        _check_images(Path(images), cfg.inputs, min_images, rep)
    if mcap is not None:
        from bim_align.io.mcap import McapConfig, image_topics

        rep.mcap_topics = image_topics(Path(mcap), McapConfig.model_validate(mcap_options or {}))
    _check_models(cfg)
    _check_bim([Path(b) for b in bim], cfg, rep)
    rep.wall_s = time.perf_counter() - t0
    return rep


def _check_correspondences(path: Path, rep: PreflightReport) -> None:
    from bim_align.io.correspondences import load_correspondences

    c = load_correspondences(path)
    rep.correspondences = len(c.correspondences)


def _check_images(image_dir: Path, limits: InputConfig, min_images: int, rep: PreflightReport) -> None:
    from bim_align.io.images import scan_headers, size_groups, size_warnings

    headers, skipped = scan_headers(image_dir, limits.max_image_pixels)
    if len(headers) < min_images:
        detail = "; ".join(f"{s.name}: {s.reason}" for s in skipped[:10])
        raise InputError(
            f"survey {image_dir} has {len(headers)} readable image(s), at least {min_images} are "
            "needed" + (f" (skipped: {detail})" if detail else "")
        )
    rep.images = len(headers)
    rep.skipped = skipped
    rep.size_groups = size_groups([(h.name, h.width, h.height, h.camera) for h in headers])
    rep.warnings += size_warnings(rep.size_groups)


def _check_models(cfg: PipelineConfig) -> None:
    try:
        from bim_align.priors.stage import validate_models
    except ModuleNotFoundError as e:  # an installation without the priors stage: nothing to check
        if e.name and "bim_align.priors.stage".startswith(e.name):
            return
        raise
    validate_models(cfg.priors)
    from bim_align.priors.building_vote import check_building_model

    check_building_model(cfg.building)


def _check_bim(paths: list[Path], cfg: PipelineConfig, rep: PreflightReport) -> None:
    lim = cfg.inputs
    meshes = read_bim_meshes(
        paths, cfg.bim, keep=True, max_zip_bytes=lim.max_zip_bytes, max_zip_ratio=lim.max_zip_ratio
    )
    for path, mesh in zip(paths, meshes):
        rep.bim.append(check_bim_size(mesh, path, lim))
        is_ifc = path.suffix.lower() in IFC_SUFFIXES
        if mesh.metres_per_unit is None:
            rep.warnings.append(
                f"{path}: the BIM's units are unknown, so its size cannot be checked and metrics "
                "in cm are not possible; set bim.units (mm, cm, m, ft, in) in the config"
            )
        if is_ifc and cfg.bim.units and metres_per_unit(cfg.bim.units) != mesh.metres_per_unit:
            rep.warnings.append(
                f"{path}: bim.units={cfg.bim.units!r} is ignored: the IFC declares its own "
                f"length unit ({mesh.units})"
            )


def check_bim_size(mesh: ElementMesh, path: str | Path, limits: InputConfig) -> BimCheck:
    """Refuse a BIM whose largest extent is not a building's (``limits``) in its declared units."""
    ext = float((mesh.vertices.max(0) - mesh.vertices.min(0)).max())
    mpu = mesh.metres_per_unit
    check = BimCheck(
        path=str(path),
        units=mesh.units,
        metres_per_unit=mpu,
        n_faces=len(mesh.faces),
        n_vertices=len(mesh.vertices),
        n_elements=len(mesh.element_ids),
        extent=ext,
        extent_m=None if mpu is None else ext * mpu,
    )
    if check.extent_m is None:
        return check
    lo, hi = limits.min_bim_extent_m, limits.max_bim_extent_m
    if lo <= check.extent_m <= hi:
        return check
    likely = likely_units(ext, lo, hi, exclude=mesh.units)
    if Path(path).suffix.lower() in IFC_SUFFIXES:
        fix = (
            f"it looks like {likely} ({_metres(ext * metres_per_unit(likely))}): fix the length unit "
            "(IfcUnitAssignment) in the export"
            if likely
            else "check the export's length unit and geometry"
        )
        declared = f"the IFC declares {mesh.units}"
    else:
        fix = (
            f"it looks like {likely} ({_metres(ext * metres_per_unit(likely))}): set bim.units: {likely} in the "
            "config"
            if likely
            else "check the export's units and geometry"
        )
        declared = f"units {mesh.units}"
    in_m = "" if mpu == 1.0 else f" = {_metres(check.extent_m)}"
    raise InputError(
        f"{path}: the BIM's largest extent is {ext:.6g} {mesh.units}{in_m} "
        f"({declared}), not a building's size ({lo:g} m to {hi:g} m, inputs.min_bim_extent_m/"
        f"max_bim_extent_m); {fix}"
    )


def _metres(x: float) -> str:
    return f"{x:,.1f} m" if x >= 1 else f"{x:.2g} m"


def likely_units(extent: float, lo_m: float, hi_m: float, exclude: str | None = None) -> str | None:
    """The common length unit that makes ``extent`` a building's size nearest a typical one, if any."""
    best: tuple[float, str] | None = None
    for u in _CANDIDATE_UNITS:
        m = metres_per_unit(u)
        if u == exclude or m is None or not lo_m <= extent * m <= hi_m:
            continue
        d = abs(math.log(extent * m / _TYPICAL_BUILDING_M))
        if best is None or d < best[0]:
            best = (d, u)
    return None if best is None else best[1]
