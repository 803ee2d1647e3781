"""M0 from a surface: a 2.5D model of the building cloud, ray cast into each view.

The projected building cloud (``segmentation.ProjectedCloudSegmenter``) leaves a hole wherever MVS
found no points: textureless roof slabs and plain walls. Here the cloud becomes a closed 2.5D
model instead: its points are binned on a grid in the ground plane (the cameras' mean 'up'), the
occupied cells are closed and hole-filled into a footprint (a slab with points on its parapet only
is filled), each footprint cell is a prism from the building's base to its height (cells without
points take their nearest occupied neighbour's height), and the prisms' outer faces are the walls.
The model is ray cast into each view through the photo's pixel centres (``masks.MeshMaskRenderer``)
and z-buffered against the dense stage's depth map: where the dense stage measured something
clearly in front of the model (a crane, a scaffold), the pixel is not building.

Thin occluders have no dense depth at survey resolution (scaffold tubes, crane lattice: 1-6 % of
their pixels have one on the zoo tuning sites, against 15-27 % for the building), and clutter the
building cluster kept grows the footprint over the ground in front of a wall. With the building
cloud cleaned by the truth, scaffold still made 48-70 k false pixels per 24 views (zoo tuning 1, 7).
So a small learned gate (``priors.surface_gate_model``, by default the network shipped in
``weights/``) vetoes the pixels it calls clearly not building: M0 = surface model AND NOT gate
background. The geometry decides the building's extent; the gate only removes.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.geometry import camera_up
from bim_align.priors.masks import MeshMaskRenderer
from bim_align.priors.segmentation import building_spacing, fit_camera

WEIGHTS = Path(__file__).parent / "weights"
"""The model files shipped with the package (``builtin:<stem>`` in the config)."""


def gate_files(value: str | None, field: str = "priors.surface_gate_model") -> tuple[Path, Path] | None:
    """(model, class map) of a gate-model setting (``field``: ``priors.surface_gate_model``,
    ``building.semantic_model``): 'builtin:<stem>' is ``WEIGHTS/<stem>.onnx``, anything else a path to
    an .onnx with ``<stem>.classes.json`` beside it; None: no model."""
    if value is None:
        return None
    if value.startswith("builtin:"):
        model = WEIGHTS / f"{value.removeprefix('builtin:')}.onnx"
        if not model.is_file():
            known = sorted(f"builtin:{p.stem}" for p in WEIGHTS.glob("*.onnx"))
            raise InputError(f"{field} '{value}' is not shipped; use one of {known} or a path")
    else:
        model = Path(value)
        if not model.is_file():
            raise InputError(f"{field} {model} does not exist (give an .onnx file or None)")
    classes = model.with_suffix(".classes.json")
    if not classes.is_file():
        raise InputError(
            f"the {field} model {model} has no class map {classes.name} beside it "
            "(a JSON list or {id: name} map; see scripts/train_zoo_segmenter.py)"
        )
    return model, classes


def gate_keeps(gate: Any, image_rgb: np.ndarray, threshold: float) -> np.ndarray:
    """[H,W] bool: the pixels whose building probability under ``gate`` (an ``OnnxSemanticSegmenter``) is at
    least ``threshold`` (sigmoid of minus the background margin; threshold 0 keeps all, 1 keeps none)."""
    t = float(threshold)
    if t <= 0 or t >= 1:
        return np.full(image_rgb.shape[:2], t <= 0, bool)
    # p = sigmoid(-margin) >= t  <=>  margin <= log(1/t - 1)
    return gate.background_margin(image_rgb) <= np.log(1.0 / t - 1.0)


def _plane_axes(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(up, e1)


def footprint_model(
    points: np.ndarray,
    up: np.ndarray,
    cell: float,
    closing_cells: int = 2,
    min_component: float = 0.05,
    base_percentile: float = 0.5,
    foot_percentile: float = 2.0,
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(vertices [V,3], faces [F,3], info) of the 2.5D prism model of a building cloud.

    ``cell`` is the grid cell (SfM units), ``closing_cells`` the closing radius in cells that joins
    a footprint across facade gaps; components smaller than ``min_component`` of the largest are
    dropped (stray points beside the building). The prisms stand on the walls' foot: the
    ``foot_percentile`` over the footprint's outer cells of their lowest point (the ``base_percentile``
    of all heights when no outer cell has points). The lowest points overall are ground and noise the
    cluster kept, and a base below the ground paints the ground in front of the walls as building; a
    base too high cuts the walls' foot off M0, and so off M3 (zoo tuning 0 / 1 / 6 / 7; old rule, the
    0.5th percentile of all heights: M0 0.822 / 0.689 / 0.766 / 0.718, M3 0.872 / 0.764 / 0.815 / 0.825;
    outer cells, 2nd percentile: M0 0.845 / 0.701 / 0.768 / 0.723, M3 0.872 / 0.779 / 0.815 / 0.825;
    5th: M0 0.847 / 0.704 / 0.774 / 0.728, M3 0.871 / 0.783 / 0.815 / 0.826 (seed 0 at M1's 0.871);
    10th: M0 0.838 / 0.708 / 0.779 / 0.734 but M3 on seed 0 0.851, below M1).
    """
    from scipy import ndimage

    P = np.asarray(points, np.float64).reshape(-1, 3)
    if len(P) < 3:
        raise InputError("the building cloud has fewer than 3 points: no surface to build M0 from")
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    e1, e2 = _plane_axes(up)
    uv = np.c_[P @ e1, P @ e2]
    h = P @ up
    pad = closing_cells + 2
    o = uv.min(0)
    ij = np.floor((uv - o) / cell).astype(np.int64) + pad
    shape = tuple(int(x) for x in ij.max(0) + pad + 1)
    hmax = np.full(shape, -np.inf)
    np.maximum.at(hmax, (ij[:, 0], ij[:, 1]), h)
    occ = np.isfinite(hmax)
    ring = ndimage.generate_binary_structure(2, 2)
    foot = ndimage.binary_closing(occ, ring, iterations=closing_cells, border_value=0) | occ
    foot = ndimage.binary_fill_holes(foot)
    comp, n = ndimage.label(foot, ring)
    if n > 1:
        area = np.bincount(comp.ravel(), minlength=n + 1)
        area[0] = 0
        foot = (area >= min_component * area.max())[comp]
    hmin = np.full(shape, np.inf)
    np.minimum.at(hmin, (ij[:, 0], ij[:, 1]), h)
    edge = foot & occ & ~ndimage.binary_erosion(foot, ring, border_value=0)
    base = (
        float(np.percentile(hmin[edge], foot_percentile))
        if edge.any()
        else float(np.percentile(h, base_percentile))
    )
    # heights: a 3x3 median over the occupied cells damps single stray points above the roof;
    # filled cells (a textureless slab's interior) take their nearest occupied cell's height
    hm = np.where(occ, hmax, np.nan)
    with warnings.catch_warnings():  # all-NaN windows (empty cells) are expected
        warnings.simplefilter("ignore", RuntimeWarning)
        med = (
            ndimage.generic_filter(hm, np.nanmedian, size=3, mode="constant", cval=np.nan)
            if hm.size < 250_000
            else hm
        )  # (the filter calls Python per cell)
    med = np.where(occ, np.fmin(hm, np.where(np.isfinite(med), med, hm)), np.nan)
    _, (ni, nj) = ndimage.distance_transform_edt(~occ, return_indices=True)
    height = np.where(foot, med[ni, nj], base)
    height = np.where(foot & (height > base), height, base)
    solid = foot & (height > base)

    Q = _prism_quads(solid, height, base)
    if len(Q) == 0:
        raise InputError("the building cloud gives an empty footprint: no surface to build M0 from")
    g = Q.reshape(-1, 3)
    u = (g[:, 0] - pad) * cell + o[0]
    v = (g[:, 1] - pad) * cell + o[1]
    V = u[:, None] * e1 + v[:, None] * e2 + g[:, 2:3] * up
    k = np.arange(len(Q))[:, None] * 4
    F = np.concatenate([k + [0, 1, 2], k + [0, 2, 3]], 0)
    info = {
        "footprint_cells": int(solid.sum()),
        "occupied_cells": int((occ & solid).sum()),
        "cell": float(cell),
        "base": base,
        "faces": len(F),
    }
    return V, F.astype(np.int64), info


def _prism_quads(solid: np.ndarray, height: np.ndarray, base: float) -> np.ndarray:
    """[N,4,3] quads, in (i, j, h) grid coordinates, of the prisms' tops and outer walls: each solid
    cell's top at its height, and a wall on every edge to a lower neighbour (or the ground)."""
    quads: list[np.ndarray] = []

    def uvh(i, j, hh):
        return np.stack(
            [
                np.broadcast_to(i, hh.shape).astype(np.float64),
                np.broadcast_to(j, hh.shape).astype(np.float64),
                hh,
            ],
            -1,
        )

    ci, cj = np.nonzero(solid)
    hc = height[ci, cj]
    quads.append(
        np.stack([uvh(ci, cj, hc), uvh(ci + 1, cj, hc), uvh(ci + 1, cj + 1, hc), uvh(ci, cj + 1, hc)], 1)
    )
    hp = np.pad(np.where(solid, height, base), 1, constant_values=base)
    for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        hn = hp[1 + ci + di, 1 + cj + dj]
        s = hn < hc
        i, j, lo, hi = ci[s], cj[s], hn[s], hc[s]
        # the shared edge of the cell and its lower neighbour
        if di == 1:
            a, b = (i + 1, j), (i + 1, j + 1)
        elif di == -1:
            a, b = (i, j), (i, j + 1)
        elif dj == 1:
            a, b = (i, j + 1), (i + 1, j + 1)
        else:
            a, b = (i, j), (i + 1, j)
        quads.append(np.stack([uvh(*a, lo), uvh(*b, lo), uvh(*b, hi), uvh(*a, hi)], 1))
    return np.concatenate(quads, 0)


def occlusion_free(
    hit: np.ndarray, z: np.ndarray, dense_z: np.ndarray | None, tolerance: float
) -> np.ndarray:
    """The surface's pixels where the dense depth (0 = none) shows nothing more than ``tolerance`` (relative) in front."""
    if dense_z is None:
        return hit
    d = np.asarray(dense_z, np.float32)
    if d.shape != hit.shape:
        d = cv2.resize(d, (hit.shape[1], hit.shape[0]), interpolation=cv2.INTER_NEAREST)
    front = np.isfinite(d) & (d > 0) & (d < z * (1.0 - tolerance))
    return hit & ~front


class SurfaceSegmenter:
    """M0 with no weights: the building cloud's 2.5D model ray cast into each view (module docstring).

    ``depth_dir`` holds the dense stage's z-depth maps (``<stem>.npy``, SfM units, 0 = none);
    without a map a view's M0 is the model's silhouette. (Z-buffering against the dense cloud's
    non-building points as well, as ``project_cloud_mask`` does, lowered M0 on zoo tuning 0 from 0.822
    to 0.810: facade points the building cluster missed count as occluders there.) ``cell_factor``
    sets the grid cell in building-cloud spacings.
    """

    def __init__(
        self,
        building_points: np.ndarray,
        cameras: dict[str, Camera],
        depth_dir: str | Path | None = None,
        cell_factor: float = 2.0,
        closing_cells: int = 2,
        depth_tolerance: float = 0.03,
        up: np.ndarray | None = None,
        gate=None,
        gate_threshold: float = 0.5,
    ):
        self.cameras = cameras
        self.gate = gate
        """An ``OnnxSemanticSegmenter`` (``background_margin``) that vetoes pixels, or None."""
        self.gate_threshold = float(gate_threshold)
        self.depth_dir = Path(depth_dir) if depth_dir is not None else None
        self.depth_tolerance = depth_tolerance
        pts = np.asarray(building_points, np.float64).reshape(-1, 3)
        if up is None:
            if not cameras:
                raise InputError("the surface segmenter needs the SfM cameras (for the up direction)")
            cams = list(cameras.values())
            up = camera_up(np.array([c.R for c in cams]))
        self.spacing = building_spacing(pts)
        V, F, self.info = footprint_model(pts, up, cell_factor * self.spacing, closing_cells)
        self.renderer = MeshMaskRenderer(V, F)
        self.name = "surface"
        self.gate_name = None if gate is None else Path(gate.model_path).name
        self.gate_counts = [0, 0]
        """[the surface model's pixels, those the gate vetoed], over the views segmented so far."""

    def dense_depth(self, name: str) -> np.ndarray | None:
        p = self.depth_dir / f"{Path(name).stem}.npy" if self.depth_dir is not None else None
        return np.load(p) if p is not None and p.is_file() else None

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        if name not in self.cameras:
            raise InputError(f"image {name} has no SfM camera: it was not registered")
        cam = fit_camera(self.cameras[name], image_rgb.shape[:2])
        hit, z = self.renderer.hits(cam)
        m = occlusion_free(hit, z, self.dense_depth(name), self.depth_tolerance)
        if self.gate is None:
            return m
        kept = m & self.gate_keeps(image_rgb)
        self.gate_counts[0] += int(m.sum())
        self.gate_counts[1] += int(m.sum() - kept.sum())
        return kept

    def gate_keeps(self, image_rgb: np.ndarray) -> np.ndarray:
        """[H,W] bool: the pixels the gate keeps (``gate_keeps``)."""
        return gate_keeps(self.gate, image_rgb, self.gate_threshold)
