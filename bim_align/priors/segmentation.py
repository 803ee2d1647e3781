"""Coarse building masks M0 (paper section 2.4): the complement of the segmented background.

Implementations of ``BackgroundSegmenter``:

- ``OnnxSemanticSegmenter``: a user-supplied semantic segmentation model (e.g. SegFormer trained on
  ADE20K, exported to ONNX) plus its class-name map. M0 is the complement of the union of the
  configured background classes (the paper's prompts, matched to the model's names by synonyms).
- ``PromptBackgroundSegmenter``: a prompt-based instance segmenter (``instances.py``) queried with
  the background prompts; M0 is the complement of the union of the instances (the paper's SAM3 use).
- ``ProjectedCloudSegmenter``: the default that needs no weights. The extracted as-built building
  cloud is projected into each SfM view, occlusion is decided with a z-buffer of the full dense
  cloud, and the splatted points are closed morphologically with a kernel set by the projected
  point spacing.
- ``SyntheticLabelSegmenter``: reads a synthetic survey's ground-truth label maps. Tests and the
  demo only.

Each is an entry of ``SEGMENTERS`` (``onnx``, ``onnx_prompt``, ``projected_cloud``, ``surface``,
``synthetic_labels``; the surface M0 itself lives in ``surface.py``): a ``SegmenterEntry`` declares the
``priors.segmenter`` name that selects it, how it is built, the ``PriorsConfig`` fields and the files its
masks depend on (its cache token), its own settings if any, and whether its outline comes from the building
cloud. Adding one is one ``register_segmenter`` call (docs/EXTENDING.md).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import cv2
import numpy as np
from pydantic import BaseModel, ValidationError

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.geometry import median_spacing
from bim_align.hashing import sha256_bytes, sha256_known
from bim_align.priors.distortion import pinhole_to_photo
from bim_align.priors.models import (
    load_names,
    open_session,
    read_signature,
    require_ranks,
    static_hw,
    to_nchw,
)

if TYPE_CHECKING:
    from bim_align.io.colmap import SparseModel
    from bim_align.priors.config import PriorsConfig


@runtime_checkable
class BackgroundSegmenter(Protocol):
    """Image -> building mask M0 (True = may be building)."""

    name: str
    """Identifies the segmenter and its model in the artifact, run.json and the per-image cache."""

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        """``image_rgb`` uint8 HxWx3, ``name`` the image file name -> bool HxW."""
        ...


# The paper's background prompts and the names the same things carry in common label sets
# (ADE20K, Cityscapes, COCO-stuff) and in our synthetic surveys. A class matches a prompt when the
# prompt or one of its synonyms equals one of the class's comma/semicolon separated names.
BACKGROUND_SYNONYMS: dict[str, list[str]] = {
    "dirt": [
        "dirt",
        "earth",
        "ground",
        "land",
        "soil",
        "sand",
        "field",
        "dirt track",
        "gravel",
        "mud",
        "terrain",
    ],
    "bush": ["bush", "shrub", "plant", "flora", "plant life", "grass", "flower", "hedge", "vegetation"],
    "tree": ["tree", "trees", "palm", "palm tree"],
    "car": [
        "car",
        "auto",
        "automobile",
        "truck",
        "van",
        "bus",
        "vehicle",
        "lorry",
        "excavator",
        "minibike",
        "bicycle",
        "motorcycle",
        "trailer",
    ],
    "sky": ["sky", "clouds"],
    "crane": ["crane", "tower crane"],
    "container": ["container", "box", "tank", "barrel", "ashcan", "trash can", "dumpster", "skip"],
    "road": ["road", "route", "street", "sidewalk", "pavement", "path", "runway", "driveway", "parking"],
    "fence": ["fence", "fencing", "railing", "rail", "bannister", "barrier", "hoarding", "guard rail"],
    "metal": ["metal", "pole", "scaffold", "scaffolding", "streetlight", "street lamp", "signboard", "sign"],
}


def _tokens(class_name: str) -> set[str]:
    parts = [p.strip().lower() for p in re.split(r"[,;/|]", class_name)]
    return {p for p in parts if p} | {class_name.strip().lower()}


def background_ids(class_names: dict[int, str], background: list[str]) -> dict[int, str]:
    """Ids of the classes that count as background: {id: the prompt it matched}."""
    out: dict[int, str] = {}
    for prompt in background:
        words = {prompt.lower(), *(s.lower() for s in BACKGROUND_SYNONYMS.get(prompt.lower(), []))}
        for cid, cname in class_names.items():
            if _tokens(cname) & words:
                out.setdefault(cid, prompt)
    return out


class OnnxSemanticSegmenter:
    """M0 from an ONNX semantic segmentation model.

    Model I/O: one input, float32 [1,3,h,w], RGB scaled to [0,1] then normalised per channel with
    ``mean``/``std`` (ImageNet by default, as SegFormer/Mask2Former exports), resized bilinearly to the
    model's static size or to ``input_size`` (h, w) when the size is dynamic. First output: logits
    [1,C,h',w'] (any h', w'; SegFormer gives h/4). Class ``c`` is named by ``class_names[c]``.

    The decision is argmax over classes, made at full resolution from the bilinearly upsampled
    margin ``max(background logits) - max(other logits)``: that equals upsampling the logits and
    taking the argmax wherever the two winners are a background and a non-background class,
    at two channels' cost instead of C.
    """

    def __init__(
        self,
        model_path: str | Path,
        class_names: str | Path | dict[int, str],
        background: list[str],
        input_size: tuple[int, int] | list[int] = (512, 512),
        mean: list[float] = (0.485, 0.456, 0.406),
        std: list[float] = (0.229, 0.224, 0.225),
        threads: int = 1,
    ):
        self.model_path = str(model_path)
        sig = read_signature(model_path, "segmentation")
        require_ranks(sig, "segmentation", first_input=(4,), first_output=(4,))
        self.class_names = (
            class_names if isinstance(class_names, dict) else load_names(class_names, "segmentation classes")
        )
        self.bg = background_ids(self.class_names, background)
        if not self.bg:
            raise InputError(
                f"segmentation classes of {model_path}: none of the background classes {background} "
                f"matches a class name ({list(self.class_names.values())[:12]}...); "
                "edit priors.background_classes or the class map"
            )
        c = sig.outputs[0].shape[1]
        if isinstance(c, int) and c > 0 and max(self.class_names) >= c:
            raise InputError(
                f"segmentation model {model_path} outputs {c} classes but its class map names id "
                f"{max(self.class_names)}: give the class map of this model"
            )
        self.hw = static_hw(sig.inputs[0], input_size)
        self.mean, self.std = list(mean), list(std)
        self._session = open_session(model_path, threads)
        self._input = sig.inputs[0].name
        self.name = f"onnx_semantic:{Path(model_path).name}"

    def logits(self, image_rgb: np.ndarray) -> np.ndarray:
        """[C,h',w'] logits of one image."""
        x = to_nchw(image_rgb, self.hw, self.mean, self.std)
        out = self._session.run(None, {self._input: x})[0]
        if out.ndim != 4 or out.shape[0] != 1:
            raise InputError(
                f"segmentation model {self.model_path} returned shape {out.shape}, expected [1,C,h,w]"
            )
        return out[0]

    def background_margin(self, image_rgb: np.ndarray) -> np.ndarray:
        """[H,W] float32 at the photo's size: max(background logits) - max(other logits); < 0 is M0.
        (+inf everywhere when every class is background.)"""
        lg = self.logits(image_rgb).astype(np.float32)
        C = lg.shape[0]
        is_bg = np.zeros(C, bool)
        is_bg[[i for i in self.bg if i < C]] = True
        H, W = image_rgb.shape[:2]
        if is_bg.all():
            return np.full((H, W), np.inf, np.float32)
        margin = lg[is_bg].max(axis=0) - lg[~is_bg].max(axis=0)
        return cv2.resize(margin, (W, H), interpolation=cv2.INTER_LINEAR)

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        return self.background_margin(image_rgb) < 0


class PromptBackgroundSegmenter:
    """M0 as the complement of the instances a prompt-based segmenter finds for the background prompts."""

    def __init__(self, instance_segmenter, background: list[str]):
        self.inst = instance_segmenter
        self.prompts = list(background)
        self.name = (
            f"prompt_background:{getattr(instance_segmenter, 'name', type(instance_segmenter).__name__)}"
        )

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        bg = np.zeros(image_rgb.shape[:2], bool)
        for m in self.inst.instances(image_rgb, self.prompts):
            bg |= m
        return ~bg


# --- the no-weights default -----------------------------------------------------------------------


def building_spacing(points: np.ndarray) -> float:
    """``median_spacing`` of a building cloud, which needs two points to be projected into the views."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) < 2:
        raise InputError("the building cloud has fewer than 2 points: cannot project it into the views")
    return median_spacing(pts) or 1e-6  # all points coincide: a tiny positive spacing keeps the splats finite


def project_to_pixels(cam: Camera, X: np.ndarray, with_index: bool = False):
    uv, z = cam.project(X)
    idx = np.nonzero((z > 0) & np.isfinite(uv).all(axis=1))[0]
    uv, z = uv[idx], z[idx]
    x = np.floor(uv[:, 0]).astype(np.int64)
    y = np.floor(uv[:, 1]).astype(np.int64)
    inside = (x >= 0) & (x < cam.width) & (y >= 0) & (y < cam.height)
    if with_index:
        return x[inside], y[inside], z[inside], idx[inside]
    return x[inside], y[inside], z[inside]


def _splat(shape: tuple[int, int], x, y, values, radii, *, reduce: str) -> np.ndarray:
    """Write each point as a disc of its own integer radius: min of values ('min') or a mask ('any')."""
    H, W = shape
    out = np.full((H, W), np.inf, np.float32) if reduce == "min" else np.zeros((H, W), np.uint8)
    for r in np.unique(radii):
        sel = radii == r
        if reduce == "min":
            buf = np.full((H, W), np.inf, np.float32)
            lin, val = y[sel] * W + x[sel], values[sel].astype(np.float32)
            order = np.lexsort((val, lin))  # by pixel, then value: the first of each pixel is its minimum
            lin, val = lin[order], val[order]
            first = np.r_[True, lin[1:] != lin[:-1]]
            buf.flat[lin[first]] = val[first]
            if r > 0:
                k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                buf = cv2.erode(buf, k, borderType=cv2.BORDER_CONSTANT, borderValue=np.inf)
            np.minimum(out, buf, out=out)
        else:
            buf = np.zeros((H, W), np.uint8)
            buf[y[sel], x[sel]] = 1
            if r > 0:
                k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
                buf = cv2.dilate(buf, k)
            out |= buf
    return out


def non_building_points(dense: np.ndarray, building: np.ndarray, radius: float) -> np.ndarray:
    """Dense points farther than ``radius`` from every building point: the possible occluders."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(building).query(dense, k=1, distance_upper_bound=radius)
    return dense[~np.isfinite(d)]


def project_cloud_mask(
    building: np.ndarray,
    occluders: np.ndarray | None,
    cam: Camera,
    spacing: float,
    close_factor: float = 2.0,
    depth_tolerance: float = 3.0,
    max_radius: int = 12,
    occluder_spacing: float | np.ndarray | None = None,
    depth_relative: float = 0.01,
) -> np.ndarray:
    """Building mask of one view from the building cloud, hidden where non-building points lie in front.

    Only non-building points can hide the building from the mask's point of view: a building point
    behind another part of the building still lies on a building pixel. Each point covers a disc of
    radius ``spacing * f / z`` pixels, ``spacing`` being its cloud's median nearest-neighbour
    distance (about half the mean gap of a randomly sampled surface, so the discs overlap), so the
    occluders' z-buffer has no gaps. A building point is hidden when an occluder is in front of it
    by more than ``depth_tolerance`` times the occluder's spacing plus
    ``max(depth_tolerance * spacing, depth_relative * z)``. The visible points' discs are closed
    with a kernel of ``close_factor`` times the median projected spacing.
    """
    H, W = cam.height, cam.width
    f = float(0.5 * (cam.K[0, 0] + cam.K[1, 1]))
    bx, by, bz = project_to_pixels(cam, building)
    mask = np.zeros((H, W), bool)
    if len(bz) == 0:
        return mask

    def radius(z: np.ndarray, sp: float | np.ndarray) -> np.ndarray:
        return np.clip(np.ceil(sp * f / z), 0, max_radius).astype(np.int64)

    if occluders is not None and len(occluders):
        osp = np.broadcast_to(
            np.asarray(spacing if occluder_spacing is None else occluder_spacing, np.float64),
            (len(occluders),),
        )
        ox, oy, oz, sel = project_to_pixels(cam, occluders, with_index=True)
        # an occluder's disc stands for a surface patch of its own spacing: only what lies behind the
        # whole patch is hidden, so a sparse straggler's large disc cannot punch holes in a wall
        front = oz + depth_tolerance * osp[sel]
        zbuf = _splat((H, W), ox, oy, front, radius(oz, osp[sel]), reduce="min")
        vis = bz <= zbuf[by, bx] + np.maximum(
            depth_tolerance * spacing, depth_relative * bz
        )  # inf: nothing in front
        bx, by, bz = bx[vis], by[vis], bz[vis]
    if len(bz) == 0:
        return mask
    m = _splat((H, W), bx, by, bz, radius(bz, spacing), reduce="any")
    k = max(1, round(close_factor * float(np.median(spacing * f / bz))))
    k = min(k, max(H, W) // 8 + 1)
    if k > 1:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    # The discs reach about one radius past the silhouette. Eroding that back raised M0's IoU on the
    # quick surveys (0.934 -> 0.939) but lowered M3 = M2 & M0 (0.971 -> 0.956 at the true pose):
    # M0's job in M3 is to cut clutter, not to trim the silhouette, so M0 stays permissive.
    return m.astype(bool)


class ProjectedCloudSegmenter:
    """M0 with no weights: the extracted building cloud projected into the SfM views.

    ``cameras`` are the SfM cameras (pinhole assumed: images are undistorted or nearly so); an
    image of another size than its camera is handled by scaling the intrinsics. The dense cloud
    minus the building (points farther than three building spacings from it) are the occluders.
    """

    def __init__(
        self,
        building_points: np.ndarray,
        dense_points: np.ndarray | None,
        cameras: dict[str, Camera],
        close_factor: float = 2.0,
        depth_tolerance: float = 3.0,
        spacing: float | None = None,
        max_occluders: int = 500_000,
        seed: int = 0,
    ):
        self.building = np.asarray(building_points, np.float64).reshape(-1, 3)
        self.cameras = cameras
        self.spacing = float(spacing) if spacing else building_spacing(self.building)
        self.occluders = None
        self.occluder_spacing = self.spacing
        if dense_points is not None:
            occ = non_building_points(
                np.asarray(dense_points, np.float64).reshape(-1, 3), self.building, 3.0 * self.spacing
            )
            if (
                len(occ) > max_occluders
            ):  # a seeded subsample: the per-point spacing below widens the discs to match
                occ = occ[np.random.default_rng(seed).choice(len(occ), max_occluders, replace=False)]
            if len(occ) >= 4:
                from scipy.spatial import cKDTree

                # per point: clutter is sampled far more densely or sparsely than the building
                d, _ = cKDTree(occ).query(occ, k=4)
                self.occluders = occ
                self.occluder_spacing = d[:, 1:].mean(axis=1)
        self.close_factor = close_factor
        self.depth_tolerance = depth_tolerance
        self.name = "projected_cloud"

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        if name not in self.cameras:
            raise InputError(f"image {name} has no SfM camera: it was not registered")
        cam = fit_camera(self.cameras[name], image_rgb.shape[:2])
        m = project_cloud_mask(
            self.building,
            self.occluders,
            cam,
            self.spacing,
            self.close_factor,
            self.depth_tolerance,
            occluder_spacing=self.occluder_spacing,
        )
        return pinhole_to_photo(m, cam)  # computed in the pinhole image, returned on the photo's grid


def fit_camera(cam: Camera, hw: tuple[int, int]) -> Camera:
    """The camera for an image of size ``hw`` (scaled intrinsics when the image was resized)."""
    H, W = hw
    if (cam.height, cam.width) == (H, W):
        return cam
    f = W / cam.width
    if abs(H / cam.height - f) > 0.02:
        raise InputError(
            f"image {cam.name} is {W}x{H} but its camera is {cam.width}x{cam.height} "
            "(a different aspect ratio): give the images the SfM used"
        )
    c = cam.scaled(f)
    c.width, c.height = W, H
    return c


# --- tests and demo only --------------------------------------------------------------------------


class SyntheticLabelSegmenter:
    """Ground-truth M0 of a synthetic survey: its ``labels/<stem>.png`` == "building". Tests and demo only."""

    def __init__(self, survey_dir: str | Path, building_label: str = "building"):
        self.root = Path(survey_dir)
        site = self.root / "site.json"
        if not site.is_file():
            raise InputError(f"{survey_dir} is not a synthetic survey (site.json missing)")
        names = {int(k): v for k, v in json.loads(site.read_text()).get("label_names", {}).items()}
        ids = [k for k, v in names.items() if v == building_label]
        if not ids:
            raise InputError(f"{site} has no label named '{building_label}'")
        self.building_id = ids[0]
        self.name = "synthetic_labels"

    def labels(self, name: str) -> np.ndarray:
        p = self.root / "labels" / f"{Path(name).stem}.png"
        lab = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if lab is None:
            raise InputError(f"synthetic label map {p} is missing or unreadable")
        return lab if lab.ndim == 2 else lab[..., 0]

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        m = self.labels(name) == self.building_id
        H, W = image_rgb.shape[:2]
        if m.shape != (H, W):
            m = cv2.resize(m.astype(np.uint8), (W, H), interpolation=cv2.INTER_NEAREST).astype(bool)
        return m


# --- the registry ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class SegmenterInputs:
    """What a segmenter may be built from (the M0 stage has all of it; a test gives what its entry needs)."""

    cfg: PriorsConfig
    sparse: SparseModel | None = None
    """The SfM model (its cameras)."""
    dense_ply: Path | None = None
    building_ply: Path | None = None
    depth_dir: Path | None = None
    """The dense stage's depth maps."""
    survey_dir: Path | None = None
    """The survey's root folder (a synthetic survey's labels are there)."""


FileSet = dict[str, "Path | list[Path] | None"]


@dataclass(frozen=True)
class SegmenterEntry:
    """One M0 segmenter: how ``priors.segmenter`` selects it, builds it, and what its masks depend on."""

    name: str
    """The ``priors.segmenter`` value that selects it."""
    kind: type | str
    """The class it builds, or its dotted path ('package.module.Class') where importing it here would be circular;
    a segmenter object is matched to its entry by it (its class or a base)."""
    build: Callable[[SegmenterInputs], BackgroundSegmenter]
    """Make the segmenter; ``InputError`` naming what is missing."""
    fields: tuple[str, ...] = ()
    """The ``PriorsConfig`` fields it reads (their values are in its cache token)."""
    files: Callable[[SegmenterInputs], FileSet] = lambda x: {}
    """The files its masks depend on (their content is in its cache token)."""
    geometric: bool = False
    """Its outline is the building cloud's (no weights): the fine stage may weigh its silhouette less."""
    options: type[BaseModel] | None = None
    """Its own settings, validated from ``priors.segmenter_options[name]``."""
    m3_source: str = "M0"
    """The M3 rule ``priors.m3_source: auto`` takes with its masks (a ``PriorsConfig.m3_source`` value)."""

    def settings(self, cfg: PriorsConfig) -> BaseModel | None:
        raw = (getattr(cfg, "segmenter_options", None) or {}).get(self.name, {})
        if self.options is None:
            if raw:
                raise InputError(
                    f"priors.segmenter_options.{self.name}: the '{self.name}' segmenter has no "
                    "settings; remove them"
                )
            return None
        try:
            return self.options.model_validate(raw)
        except ValidationError as e:
            raise InputError(f"priors.segmenter_options.{self.name} is not valid: {e}") from e

    def cache_token(self, seg: BackgroundSegmenter, x: SegmenterInputs) -> str:
        """What an M0 mask depends on besides its image and camera: the segmenter's name, the declared fields'
        values, the declared files' content and its own settings."""
        opts = self.settings(x.cfg)
        parts = [
            self.name,
            getattr(seg, "name", type(seg).__name__),
            {f: getattr(x.cfg, f) for f in self.fields},
            {k: _content(v) for k, v in sorted(self.files(x).items())},
            opts.model_dump() if opts is not None else None,
        ]
        return sha256_bytes(json.dumps(parts, sort_keys=True, default=str).encode())


def _content(files: Path | list[Path] | None) -> str:
    paths = files if isinstance(files, list) else [files]
    return sha256_bytes(
        "".join(sha256_known(p) if p is not None and Path(p).is_file() else "none" for p in paths).encode()
    )


SEGMENTERS: dict[str, SegmenterEntry] = {}
"""The M0 segmenters by name (``priors.segmenter``; 'auto' picks among the built-ins, see ``model_choice``)."""


def register_segmenter(entry: SegmenterEntry) -> SegmenterEntry:
    """Add a segmenter (a name already taken is an error: a plugin must not silently replace a built-in)."""
    if entry.name in SEGMENTERS or entry.name == "auto":
        raise ValueError(f"a segmenter named '{entry.name}' already exists; choose another name")
    SEGMENTERS[entry.name] = entry
    return entry


def segmenter_entry(name: str) -> SegmenterEntry:
    if name not in SEGMENTERS:
        raise InputError(
            f"priors.segmenter '{name}' is not a segmenter; use 'auto' or one of {sorted(SEGMENTERS)}"
        )
    return SEGMENTERS[name]


def build_segmenter(name: str, x: SegmenterInputs) -> BackgroundSegmenter:
    """The segmenter registered as ``name``, built from ``x``."""
    return segmenter_entry(name).build(x)


def segmenter_cache_token(seg: BackgroundSegmenter, x: SegmenterInputs) -> str:
    """The cache token of a segmenter object: its entry's (recognised by class), else its name's alone."""
    entry = next((e for e in SEGMENTERS.values() if _is_kind(seg, e.kind)), None)
    if entry is None:  # an object the caller built itself: only its name is known
        return sha256_bytes(json.dumps([getattr(seg, "name", type(seg).__name__)]).encode())
    return entry.cache_token(seg, x)


def _is_kind(seg: Any, kind: type | str) -> bool:
    if isinstance(kind, type):
        return isinstance(seg, kind)
    return any(f"{c.__module__}.{c.__qualname__}" == kind for c in type(seg).__mro__)


def auto_m3_source(segmenter_name: str) -> str:
    """The M3 rule ``priors.m3_source: auto`` takes with the named segmenter's masks ('M0' when unknown)."""
    entry = SEGMENTERS.get(segmenter_name)
    return entry.m3_source if entry is not None else "M0"


def outline_from_building_cloud(segmenter_name: str) -> bool:
    """Whether the masks of the segmenter named so (in a priors artifact) are the building cloud's outline."""
    entry = SEGMENTERS.get(segmenter_name)
    return entry is not None and entry.geometric


def _needs_cloud(x: SegmenterInputs, name: str) -> tuple[SparseModel, Path]:
    if x.sparse is None or x.building_ply is None:
        raise InputError(f"the {name} segmenter needs the SfM model and dense/building.ply")
    return x.sparse, x.building_ply


def _build_onnx(x: SegmenterInputs) -> BackgroundSegmenter:
    from bim_align.priors.model_choice import validate_models

    cfg = x.cfg
    validate_models(cfg.model_copy(update={"segmenter": "onnx"}))
    return OnnxSemanticSegmenter(
        cfg.segmentation_model,
        cfg.segmentation_classes,
        cfg.background_classes,
        cfg.segmentation_input_size,
        cfg.segmentation_mean,
        cfg.segmentation_std,
    )


def _build_prompt(x: SegmenterInputs) -> BackgroundSegmenter:
    from bim_align.priors.model_choice import make_instance_segmenter

    inst = make_instance_segmenter(x.cfg.model_copy(update={"instance_segmenter": "onnx"}))
    return PromptBackgroundSegmenter(inst, x.cfg.background_classes)


def _build_projected(x: SegmenterInputs) -> BackgroundSegmenter:
    from bim_align.priors.inputs import read_points

    sparse, building = _needs_cloud(x, "projected-cloud")
    dense = read_points(x.dense_ply) if x.dense_ply is not None and x.dense_ply.is_file() else None
    return ProjectedCloudSegmenter(
        read_points(building),
        dense,
        sparse.cameras,
        x.cfg.projection_close_factor,
        x.cfg.projection_depth_tolerance,
    )


def _build_surface(x: SegmenterInputs) -> BackgroundSegmenter:
    from bim_align.priors.inputs import read_points
    from bim_align.priors.surface import SurfaceSegmenter

    sparse, building = _needs_cloud(x, "surface")
    return SurfaceSegmenter(
        read_points(building),
        sparse.cameras,
        x.depth_dir,
        x.cfg.surface_cell_factor,
        x.cfg.surface_closing_cells,
        x.cfg.surface_depth_tolerance,
        gate=surface_gate(x.cfg),
        gate_threshold=x.cfg.surface_gate_threshold,
    )


def surface_gate(cfg: PriorsConfig) -> OnnxSemanticSegmenter | None:
    """The surface M0's gate model (``priors.surface_gate_model``), or None when there is none."""
    return gate_segmenter(cfg.surface_gate_model, cfg)


def gate_segmenter(
    value: str | None, cfg: PriorsConfig, field: str = "priors.surface_gate_model"
) -> OnnxSemanticSegmenter | None:
    """The building-or-not model a setting names (``surface.gate_files``), with ``cfg``'s input size,
    normalisation and background classes (plus its own 'not building'); None for no model."""
    from bim_align.priors.surface import gate_files

    files = gate_files(value, field)
    if files is None:
        return None
    model, classes = files
    return OnnxSemanticSegmenter(
        model,
        classes,
        [*cfg.background_classes, "not building"],
        cfg.segmentation_input_size,
        cfg.segmentation_mean,
        cfg.segmentation_std,
    )


def _surface_files(x: SegmenterInputs) -> FileSet:
    from bim_align.priors.surface import gate_files

    files: FileSet = {"building": x.building_ply, "depth": _depth_maps(x)}
    gate = gate_files(x.cfg.surface_gate_model)
    if gate is not None:
        files.update(gate_model=gate[0], gate_classes=gate[1])
    return files


def _build_synthetic(x: SegmenterInputs) -> BackgroundSegmenter:
    if x.survey_dir is None:
        raise InputError(
            "priors.segmenter='synthetic_labels' needs a synthetic survey folder (tests and the demo)"
        )
    return SyntheticLabelSegmenter(x.survey_dir)


def _depth_maps(x: SegmenterInputs) -> list[Path]:
    return sorted(x.depth_dir.glob("*.npy")) if x.depth_dir is not None and x.depth_dir.is_dir() else []


def _onnx_files(x: SegmenterInputs) -> FileSet:
    return {"model": _path(x.cfg.segmentation_model), "classes": _path(x.cfg.segmentation_classes)}


def _prompt_files(x: SegmenterInputs) -> FileSet:
    c = x.cfg
    return {
        "encoder": _path(c.instance_encoder),
        "decoder": _path(c.instance_decoder),
        "vocabulary": _path(c.instance_vocabulary),
    }


def _path(p: str | None) -> Path | None:
    return Path(p) if p else None


_NORM = ("segmentation_mean", "segmentation_std")
register_segmenter(
    SegmenterEntry(
        "onnx",
        OnnxSemanticSegmenter,
        _build_onnx,
        fields=("background_classes", "segmentation_input_size", *_NORM),
        files=_onnx_files,
    )
)
register_segmenter(
    SegmenterEntry(
        "onnx_prompt",
        PromptBackgroundSegmenter,
        _build_prompt,
        fields=("background_classes", "instance_input_size", "instance_score_threshold", *_NORM),
        files=_prompt_files,
    )
)
register_segmenter(
    SegmenterEntry(
        "projected_cloud",
        ProjectedCloudSegmenter,
        _build_projected,
        fields=("projection_close_factor", "projection_depth_tolerance"),
        files=lambda x: {"building": x.building_ply, "dense": x.dense_ply},
        geometric=True,
        m3_source="photo_consistency",
    )
)
register_segmenter(
    SegmenterEntry(
        "surface",
        "bim_align.priors.surface.SurfaceSegmenter",
        _build_surface,
        fields=(
            "surface_cell_factor",
            "surface_closing_cells",
            "surface_depth_tolerance",
            "surface_gate_model",
            "surface_gate_threshold",
            "background_classes",
            *_NORM,
        ),
        files=_surface_files,
        geometric=True,
        m3_source="evidence_M0",
    )
)
register_segmenter(SegmenterEntry("synthetic_labels", SyntheticLabelSegmenter, _build_synthetic))
