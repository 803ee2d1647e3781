"""Photos with the aligned BIM's visible edges drawn over them, one set per stage (paper Figure 2).

``OUT/overlays/<stage>/<stem>.jpg`` for every stage matrix the run has (init, icp, coarse, fine, and
the manual baseline or the oracle when their transforms are known), and ``OUT/overlays/
contact_sheet.jpg``: rows are the photo and the stages, columns a few views, as in the paper.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from bim_align.align.alignment_file import final_matrix, read_alignment, stage_matrices
from bim_align.cameras import Camera
from bim_align.evaluate.config import EvaluateConfig
from bim_align.evaluate.edges import DepthBuffer, draw_polylines, feature_edges, visible_edges
from bim_align.geometry import transform_points
from bim_align.io.bim import load_mesh_npz, run_bim_mesh_path
from bim_align.run_folder import RunFolder, atomic_file

STAGE_ORDER: tuple[str, ...] = ("init", "icp", "coarse_3dgs", "coarse", "fine", "manual", "oracle")
"""Order in which stages appear in overlays and reports (others follow, sorted)."""

STAGE_COLORS_BGR: dict[str, tuple[int, int, int]] = {
    "init": (40, 40, 230),  # red: the starting guess
    "icp": (0, 150, 255),  # orange
    "coarse": (0, 220, 255),  # yellow
    "fine": (255, 110, 0),  # blue, as the paper draws its overlays
    "manual": (60, 200, 60),  # green
    "oracle": (255, 255, 255),  # white
}


def ordered_stages(names: list[str] | set[str] | dict) -> list[str]:
    names = list(names)
    known = [s for s in STAGE_ORDER if s in names]
    return known + sorted(s for s in names if s not in STAGE_ORDER)


def stage_transforms(run_dir: str | Path) -> dict[str, np.ndarray]:
    """BIM->SfM similarity of every stage the run folder knows, in ``STAGE_ORDER``.

    ``alignment.json`` ``stages`` first; a baseline the evaluation computed (``metrics.json``
    stages carrying ``bim_to_sfm``, e.g. manual and oracle) fills stages alignment.json lacks.
    """
    run = RunFolder(run_dir)
    out: dict[str, np.ndarray] = {}
    doc = read_alignment(run)  # alignment.json has one reader/writer
    out.update(stage_matrices(doc))
    final = final_matrix(doc)
    if not out and final is not None:
        out["final"] = final
    if run.metrics_json.is_file():
        try:
            mdata = json.loads(run.metrics_json.read_text())
        except json.JSONDecodeError:
            mdata = {}
        for k, v in (mdata.get("stages") or {}).items():
            T = v.get("bim_to_sfm") if isinstance(v, dict) else None
            if T is not None and k not in out:
                out[k] = np.asarray(T, dtype=np.float64)
    return {k: out[k] for k in ordered_stages(out)}


def load_photo(path: Path | None, cam: Camera) -> np.ndarray:
    """The photo as BGR uint8 at the camera's size; a grey canvas when it cannot be read."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR) if path is not None and path.is_file() else None
    if img is None:
        return np.full((cam.height, cam.width, 3), 96, np.uint8)
    if img.shape[1] != cam.width or img.shape[0] != cam.height:
        img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    return img


def label(img: np.ndarray, text: str, color: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Write ``text`` in the top-left corner on a dark box, scaled to the image size."""
    out = img.copy()
    scale = max(0.4, img.shape[1] / 900)
    th = max(1, round(scale * 1.5))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, th)
    cv2.rectangle(out, (0, 0), (w + 10, h + base + 10), (0, 0, 0), -1)
    cv2.putText(out, text, (5, h + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, color, th, cv2.LINE_AA)
    return out


@dataclass
class StageOverlay:
    image: np.ndarray
    """BGR uint8 photo with the edges drawn."""
    coverage: float
    """Fraction of pixels the mesh covers in this view (0: the BIM is out of view)."""
    n_polylines: int


def overlay_view(
    photo: np.ndarray,
    cam: Camera,
    edges_world: np.ndarray,
    depth: DepthBuffer,
    cfg: EvaluateConfig,
    color: tuple[int, int, int] = (255, 110, 0),
) -> StageOverlay:
    """Draw the visible edges (already in the camera's world frame) over one photo.

    Hidden lines are removed in a pinhole image that holds every ray of the photo
    (``Camera.pinhole_cover``: with barrel distortion the photo sees past the pinhole image of its
    ``K``); the visible runs are then drawn through the lens model onto the photo.
    """
    view = cam.pinhole_cover()
    zbuf = depth.zdepth(view)
    drawing = visible_edges(
        edges_world,
        view,
        zbuf,
        occlusion_tolerance=cfg.occlusion_tolerance,
        window_px=cfg.occlusion_window_px,
        min_run_px=cfg.min_run_px,
    )
    shift = view.K[:2, 2] - cam.K[:2, 2]  # cover pixels -> pinhole pixels of cam.K
    # Line width follows the image size so overlays read the same on 320 px and 4000 px photos.
    thickness = max(1, round(cfg.line_px * max(cam.width, cam.height) / 1000))
    img = draw_polylines(
        photo, [pl - shift for pl in drawing.polylines], cam, color=color, thickness=thickness
    )
    return StageOverlay(img, float(np.isfinite(zbuf).mean()), len(drawing.polylines))


def pick_spread(names: list[str], k: int) -> list[str]:
    """``k`` names evenly spread over the (sorted) list, so overlays cover the whole survey."""
    names = sorted(names)
    if k <= 0 or not names:
        return []
    if k >= len(names):
        return names
    idx = np.unique(np.round(np.linspace(0, len(names) - 1, k)).astype(int))
    return [names[i] for i in idx]


@dataclass
class OverlayResult:
    stages: dict[str, list[str]] = field(default_factory=dict)
    """Stage -> overlay paths relative to the run folder."""
    contact_sheet: str | None = None
    """Relative path of the contact sheet, when one was written."""
    views: list[str] = field(default_factory=list)
    """Images the overlays were drawn on."""
    contact_views: list[str] = field(default_factory=list)
    coverage: dict[str, dict[str, float]] = field(default_factory=dict)
    """Stage -> image -> fraction of the view the aligned BIM covers."""
    missing: list[str] = field(default_factory=list)
    """What could not be drawn and why (for the report)."""


def _photo_paths(run: RunFolder) -> dict[str, Path]:
    if not run.survey_json.is_file():
        return {}
    data = json.loads(run.survey_json.read_text())
    root = Path(data.get("image_dir", ""))
    return {rec["name"]: root / rec["name"] for rec in data.get("images", [])}


def bim_mesh_path(run_dir: str | Path) -> Path:
    """The float64 BIM of the run (``io.bim.run_bim_mesh_path``)."""
    return run_bim_mesh_path(RunFolder(run_dir).root)


def write_overlays(
    run_dir: str | Path, cfg: EvaluateConfig | None = None, stages: dict[str, np.ndarray] | None = None
) -> OverlayResult:
    """Write ``overlays/<stage>/<stem>.jpg`` and ``overlays/contact_sheet.jpg``; never raises on a partial run.

    ``stages`` overrides the transforms read from the run folder (stage name -> BIM->SfM 4x4).
    """
    from bim_align.io.colmap import read_sparse_model

    cfg = cfg or EvaluateConfig()
    run = RunFolder(run_dir)
    res = OverlayResult()
    stages = stage_transforms(run.root) if stages is None else {k: stages[k] for k in ordered_stages(stages)}
    if not stages:
        res.missing.append("no alignment stages (alignment.json missing or empty): no overlays")
        return res
    mesh_path = bim_mesh_path(run.root)
    if not mesh_path.is_file():
        res.missing.append(f"BIM mesh {mesh_path.relative_to(run.root)} missing: no overlays")
        return res
    try:
        model = read_sparse_model(run.sfm_dir)
    except Exception as e:  # noqa: BLE001 - a partial run: say why instead of failing the report
        res.missing.append(f"SfM model unreadable ({e}): no overlays")
        return res
    mesh = load_mesh_npz(mesh_path)
    edges_bim = feature_edges(mesh, cfg.edge_angle_deg)
    photos = _photo_paths(run)
    views = pick_spread(list(model.cameras), cfg.overlay_max_images)
    res.views = views
    cams: dict[str, Camera] = {}
    base: dict[str, np.ndarray] = {}
    for name in views:
        cam = model.cameras[name]
        f = min(1.0, cfg.overlay_max_side / max(cam.width, cam.height))
        # Load at full size (the camera's), then downscale photo and camera together.
        photo = load_photo(photos.get(name), cam)
        if photos.get(name) is None or not photos[name].is_file():
            res.missing.append(f"photo {name} not found: drawn on grey")
        if f < 1.0:
            cam = cam.scaled(f)
            photo = cv2.resize(photo, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        cams[name], base[name] = cam, photo
    drawn: dict[str, dict[str, np.ndarray]] = {}
    for stage, T in stages.items():
        depth = DepthBuffer(transform_points(T, mesh.vertices), np.asarray(mesh.faces))
        edges_w = transform_points(T, edges_bim.reshape(-1, 3)).reshape(-1, 2, 3)
        color = STAGE_COLORS_BGR.get(stage, (255, 0, 255))
        out_dir = run.overlays_dir / stage
        out_dir.mkdir(parents=True, exist_ok=True)
        res.stages[stage], res.coverage[stage], drawn[stage] = [], {}, {}
        for name in views:
            ov = overlay_view(base[name], cams[name], edges_w, depth, cfg, color)
            img = label(ov.image, f"{stage}  {name}", color)
            path = out_dir / f"{Path(name).stem}.jpg"
            with atomic_file(path) as tmp:
                cv2.imwrite(str(tmp), img, [cv2.IMWRITE_JPEG_QUALITY, 90])
            res.stages[stage].append(str(path.relative_to(run.root)))
            res.coverage[stage][name] = ov.coverage
            drawn[stage][name] = ov.image
    # Contact sheet views: those where the last stage shows the BIM, spread over the survey.
    last = list(stages)[-1]
    seen = [n for n in views if res.coverage[last].get(n, 0.0) > 0.0] or views
    res.contact_views = pick_spread(seen, cfg.contact_sheet_views)
    if res.contact_views:
        sheet = contact_sheet(base, drawn, res.contact_views)
        path = run.overlays_dir / "contact_sheet.jpg"
        with atomic_file(path) as tmp:
            cv2.imwrite(str(tmp), sheet, [cv2.IMWRITE_JPEG_QUALITY, 88])
        res.contact_sheet = str(path.relative_to(run.root))
    return res


def contact_sheet(
    photos: dict[str, np.ndarray],
    drawn: dict[str, dict[str, np.ndarray]],
    views: list[str],
    tile_width: int = 480,
) -> np.ndarray:
    """Grid with one column per view and one row for the photo then each stage (paper Figure 2)."""
    rows = [("photo", photos)] + [(s, drawn[s]) for s in drawn]
    tw = min(tile_width, min(photos[v].shape[1] for v in views))
    th = max(round(tw * photos[v].shape[0] / photos[v].shape[1]) for v in views)
    gap = 4
    H = len(rows) * th + (len(rows) + 1) * gap
    W = len(views) * tw + (len(views) + 1) * gap
    sheet = np.full((H, W, 3), 30, np.uint8)
    for r, (stage, imgs) in enumerate(rows):
        for c, v in enumerate(views):
            img = imgs[v]
            h = round(tw * img.shape[0] / img.shape[1])
            tile = cv2.resize(img, (tw, h), interpolation=cv2.INTER_AREA)
            if c == 0:
                tile = label(tile, stage, STAGE_COLORS_BGR.get(stage, (255, 255, 255)))
            y, x = gap + r * (th + gap), gap + c * (tw + gap)
            sheet[y : y + h, x : x + tw] = tile
    return sheet
