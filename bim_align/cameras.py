"""Cameras in the OpenCV/COLMAP convention (x right, y down, z forward), lens models by pycolmap.

``cam_from_world`` is a 4x4 rigid transform; pixel centres sit at +0.5 (the pixel (0, 0) covers
[0, 1) x [0, 1)), as in COLMAP. ``K`` is the pinhole part of the camera and is authoritative for
the focal length and principal point; ``model``/``params`` add the COLMAP lens model.

Two pixel grids, never mixed up:

* the photo's pixels (the image as taken, SfM keypoints, annotated correspondences):
  ``project_photo`` / ``rays_photo``, through ``pycolmap.Camera`` (``img_from_cam``,
  ``cam_ray_from_img``) for every COLMAP model;
* the pinhole image of the same ``K`` and size (renderer, ray caster, MVS, 3DGS): ``project`` /
  ``rays``. ``undistort_image`` resamples a photo into it, ``distort_image`` a pinhole map back
  onto the photo, ``pinhole()`` is its camera.

This module is the one owner of lens models: no caller repeats a distortion polynomial.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from bim_align.errors import InputError

if TYPE_CHECKING:
    import pycolmap

PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclass
class Camera:
    name: str
    """Image file name."""
    K: np.ndarray
    """3x3 intrinsics."""
    cam_from_world: np.ndarray
    """4x4 rigid transform, world -> camera."""
    width: int
    height: int
    model: str = "PINHOLE"
    params: list[float] = field(default_factory=list)
    """COLMAP camera parameters in the model's order (focal/principal point as in ``K``)."""

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    def world_to_cam(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R.T + self.t

    # --- the pinhole image of K -----------------------------------------------------------------

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N,3] -> (pinhole pixels of ``K`` [N,2], depth z [N]); no lens model."""
        Xc = self.world_to_cam(X)
        z = Xc[:, 2]
        uvw = Xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, z

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pinhole pixels [N,2] -> (origins [N,3], unit directions [N,3]) in world coordinates."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        uv1 = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1)
        return self._world_rays(uv1 @ np.linalg.inv(self.K).T)

    def _world_rays(self, d_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        d = d_cam @ self.R  # R^T d_cam, row form
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.repeat(self.center[None], len(d), axis=0), d

    # --- the photo (lens model) -----------------------------------------------------------------

    @property
    def has_distortion(self) -> bool:
        """Whether the photo differs from the pinhole image of ``K`` (a fisheye always does)."""
        if self.model.upper() in PINHOLE_MODELS:
            return False
        c = self.colmap()
        return bool(c.is_perspective_fisheye() or not c.is_undistorted())

    def colmap(self) -> pycolmap.Camera:
        """This camera's lens as a ``pycolmap.Camera`` (focal length and principal point from ``K``)."""
        import pycolmap

        model = self.model.upper()
        try:
            c = pycolmap.Camera.create_from_model_name(1, model, 1.0, int(self.width), int(self.height))
        except ValueError as e:
            raise InputError(
                f"camera {self.name}: unknown COLMAP model {self.model!r}; use a COLMAP camera model"
            ) from e
        if not c.is_perspective():
            raise InputError(
                f"camera {self.name}: model {model} has no pinhole image plane; use a perspective model"
            )
        p = np.asarray(c.params, dtype=np.float64)
        if self.params:
            if len(self.params) != len(p):
                raise InputError(
                    f"camera {self.name}: {len(self.params)} parameters for {model} "
                    f"({c.params_info}); fix the camera's params"
                )
            p = np.asarray(self.params, dtype=np.float64).copy()
        elif c.extra_params_idxs():
            raise InputError(f"camera {self.name}: model {model} without parameters ({c.params_info})")
        fi, pi = c.focal_length_idxs(), c.principal_point_idxs()
        # K is exact under ``scaled`` (fx and fy may differ by the rounding of the new size)
        p[fi] = [0.5 * (self.K[0, 0] + self.K[1, 1])] if len(fi) == 1 else [self.K[0, 0], self.K[1, 1]]
        p[pi] = [self.K[0, 2], self.K[1, 2]]
        c.params = p
        return c

    def project_photo(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N,3] -> (photo pixels [N,2], depth z [N]) through the lens model.

        NaN pixels where a point is behind the camera or outside the lens model's field (where
        the distortion polynomial folds back, a point would land on a wrong pixel inside the photo).
        """
        Xc = self.world_to_cam(X)
        z = Xc[:, 2]
        if not self.has_distortion:
            uv, _ = self.project(X)
        else:
            uv = _lens_image(self.colmap(), Xc)
        uv = np.where((z > 0)[:, None], uv, np.nan)
        return uv, z

    def rays_photo(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Photo pixels [N,2] -> (origins [N,3], unit directions [N,3]) through the lens model."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return self.rays(pixels)
        return self._world_rays(self.colmap().cam_ray_from_img(pixels))

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Pinhole pixels of ``K`` [N,2] -> photo pixels [N,2] (NaN outside the lens model's field)."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return uv
        xy1 = np.concatenate([uv, np.ones((len(uv), 1))], axis=1) @ np.linalg.inv(self.K).T
        return _lens_image(self.colmap(), xy1)

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Photo pixels [N,2] -> pinhole pixels of ``K`` [N,2]."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        if not self.has_distortion:
            return uv
        xy = self.colmap().cam_from_img(uv)
        return xy @ self.K[:2, :2].T + self.K[:2, 2]

    def pinhole(self) -> Camera:
        """The pinhole camera of the same ``K``, size and pose (the camera of ``undistort_image``)."""
        K = self.K.copy()
        return Camera(
            self.name,
            K,
            self.cam_from_world.copy(),
            self.width,
            self.height,
            "PINHOLE",
            [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )

    def pinhole_cover(self, max_growth: float = 1.5) -> Camera:
        """A pinhole camera of the same focal lengths whose image holds every ray of the photo.

        Barrel distortion puts the photo's border beyond the pinhole image of ``K``; this camera
        extends that image (same pixels of ``K`` shifted by ``K_cover - K`` in the principal
        point) to the photo's border rays, by at most ``max_growth`` times the size (fisheye).
        Without distortion it is ``pinhole()``.
        """
        if not self.has_distortion:
            return self.pinhole()
        W, H = self.width, self.height
        t = np.linspace(0.0, 1.0, 65)
        border = np.concatenate(
            [
                np.c_[t * W, np.zeros_like(t)],
                np.c_[t * W, np.full_like(t, H)],
                np.c_[np.zeros_like(t), t * H],
                np.c_[np.full_like(t, W), t * H],
            ]
        )
        q = self.undistort_points(border)
        q = q[np.isfinite(q).all(axis=1)]
        grow = (max_growth - 1.0) / 2.0
        lo = (
            np.maximum(np.floor(np.minimum(q.min(axis=0), 0.0)), [-grow * W, -grow * H])
            if len(q)
            else np.zeros(2)
        )
        hi = (
            np.minimum(np.ceil(np.maximum(q.max(axis=0), [W, H])), [(1 + grow) * W, (1 + grow) * H])
            if len(q)
            else np.array([W, H], float)
        )
        K = self.K.copy()
        K[:2, 2] -= lo
        return Camera(
            self.name,
            K,
            self.cam_from_world.copy(),
            int(hi[0] - lo[0]),
            int(hi[1] - lo[1]),
            "PINHOLE",
            [K[0, 0], K[1, 1], K[0, 2], K[1, 2]],
        )

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by ``factor`` (pixel-centre convention kept)."""
        K = self.K.copy()
        K[0, :] *= factor
        K[1, :] *= factor
        cam = Camera(
            self.name,
            K,
            self.cam_from_world.copy(),
            max(1, round(self.width * factor)),
            max(1, round(self.height * factor)),
            self.model,
            list(self.params),
        )
        if cam.params:  # keep params consistent with K (the distortion terms are scale-free)
            cam.params = [float(p) for p in cam.colmap().params]
        return cam

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "K": self.K.tolist(),
            "cam_from_world": self.cam_from_world.tolist(),
            "width": self.width,
            "height": self.height,
            "model": self.model,
            "params": list(self.params),
        }

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        return cls(
            d["name"],
            np.asarray(d["K"], dtype=np.float64),
            np.asarray(d["cam_from_world"], dtype=np.float64),
            int(d["width"]),
            int(d["height"]),
            d.get("model", "PINHOLE"),
            list(d.get("params", [])),
        )


def mean_diagonal_px(cameras: Iterable[Camera]) -> float:
    """The photos' mean diagonal in pixels: the unit of the sub-pixel checks' per-mille thresholds."""
    return float(np.mean([np.hypot(c.width, c.height) for c in cameras]))


def _lens_image(c: pycolmap.Camera, Xc: np.ndarray) -> np.ndarray:
    """Camera-frame points [N,3] (z > 0) -> photo pixels, NaN where the lens model folds back.

    A radial polynomial (k1 < 0) has a largest radius; rays beyond it map back inside the photo.
    A pixel is kept only where the image radius still grows with the ray's angle (checked with a
    second, slightly wider ray: two projections, any model).
    """
    Xc = np.asarray(Xc, dtype=np.float64).reshape(-1, 3)
    if len(Xc) == 0:
        return np.zeros((0, 2))
    uv = c.img_from_cam(Xc, check_cheirality=False)
    wider = Xc.copy()
    wider[:, :2] *= 1.0 + 1e-4
    du = c.img_from_cam(wider, check_cheirality=False)
    du -= uv  # outward step of the pixel; the radius grows when it points away from the centre
    uv_c = uv - [c.principal_point_x, c.principal_point_y]
    grows = du[:, 0] * uv_c[:, 0] + du[:, 1] * uv_c[:, 1] > 0
    centre = Xc[:, 0] ** 2 + Xc[:, 1] ** 2 < 1e-18 * Xc[:, 2] ** 2
    uv[~(grows | centre)] = np.nan
    return uv


# --- whole images ---------------------------------------------------------------------------------

_MAPS: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_MAPS_BYTES = 256 << 20  # a few lenses x working sizes; one 20 MP map pair alone is 160 MB


def _grid(width: int, height: int) -> np.ndarray:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64) + 0.5, np.arange(height, dtype=np.float64) + 0.5)
    return np.stack([u.ravel(), v.ravel()], axis=1)


_MAP_STEP = 4  # lens maps are smooth: exact every 4 px, bilinear between (< 0.02 px, tested)


def _dense_map(fn, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps of a smooth pixel function ``fn`` ([N,2] -> [N,2]) over a width x height grid.

    ``fn`` runs on a grid of nodes every ``_MAP_STEP`` px (one node beyond each border) and
    cv2.resize interpolates bilinearly between them: 16x fewer lens evaluations than every pixel.
    """
    s = _MAP_STEP
    nx, ny = -(-width // s) + 2, -(-height // s) + 2
    # node k sits where cv2.resize samples source index k: pixel centre (k - 0.5) s, offset by a node
    u, v = np.meshgrid((np.arange(nx) - 0.5) * s, (np.arange(ny) - 0.5) * s)
    nodes = fn(np.stack([u.ravel(), v.ravel()], axis=1)) - 0.5  # cv2 samples at integer centres
    out = []
    for k in range(2):
        coarse = nodes[:, k].reshape(ny, nx).astype(np.float32)
        fine = cv2.resize(coarse, (nx * s, ny * s), interpolation=cv2.INTER_LINEAR)[
            s : s + height, s : s + width
        ]
        fine = np.ascontiguousarray(fine)
        fine[np.isnan(fine)] = -1e6  # outside the lens model's field: the border value
        out.append(fine)
    return out[0], out[1]


def _cached_maps(kind: str, cam: Camera, target: Camera) -> tuple[np.ndarray, np.ndarray]:
    """cv2.remap maps: for each pixel of the output grid, where to sample the input."""
    c = cam.colmap()
    key = (
        kind,
        c.model_name,
        cam.width,
        cam.height,
        tuple(np.round(c.params, 9)),
        target.width,
        target.height,
        tuple(np.round(target.K.ravel(), 9)),
    )
    if key in _MAPS:
        _MAPS.move_to_end(key)
        return _MAPS[key]
    if kind == "undistort":  # output: the pinhole target; input: the photo
        to_cam, lens = np.linalg.inv(target.K), cam.has_distortion

        def fn(pix: np.ndarray) -> np.ndarray:
            rays = np.concatenate([pix, np.ones((len(pix), 1))], axis=1) @ to_cam.T
            return _lens_image(c, rays) if lens else (rays @ cam.K.T)[:, :2]

        maps = _dense_map(fn, target.width, target.height)
    else:  # output: the photo; input: the pinhole target
        maps = _dense_map(
            lambda pix: c.cam_from_img(pix) @ target.K[:2, :2].T + target.K[:2, 2], cam.width, cam.height
        )
    _MAPS[key] = maps
    while len(_MAPS) > 1 and sum(a.nbytes + b.nbytes for a, b in _MAPS.values()) > _MAPS_BYTES:
        _MAPS.popitem(last=False)
    return maps


def photo_grid_pinhole(cam: Camera) -> np.ndarray:
    """[H*W,2] pinhole pixels of ``cam.K`` of every photo pixel centre (row-major), NaN outside the lens field.

    From the cached resampling maps (within 0.02 px of ``undistort_points``, 16x fewer lens
    evaluations): the mask stages cast one ray per photo pixel of every view.
    """
    if not cam.has_distortion:
        return _grid(cam.width, cam.height)
    mx, my = _cached_maps("distort", cam, cam.pinhole())
    g = np.stack([mx.ravel(), my.ravel()], axis=1).astype(np.float64) + 0.5
    g[g[:, 0] < -1e5] = np.nan
    return g


def _remap(a: np.ndarray, maps: tuple[np.ndarray, np.ndarray], nearest: bool, replicate: bool) -> np.ndarray:
    src = a.astype(np.uint8) if a.dtype == bool else a
    out = cv2.remap(
        src,
        maps[0],
        maps[1],
        cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE if replicate else cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    return out.astype(bool) if a.dtype == bool else out


def undistort_image(
    a: np.ndarray, cam: Camera, target: Camera | None = None, nearest: bool = False, replicate: bool = False
) -> np.ndarray:
    """A photo-grid array (image, mask, depth) of ``cam`` resampled into a pinhole image.

    ``target`` is the pinhole camera of the output (default ``cam.pinhole()``: same ``K`` and
    size; ``cam.pinhole().scaled(f)`` undistorts and downsizes in one pass, never holding a
    full-size undistorted copy). ``nearest`` for masks and depths (no blending across edges);
    ``replicate`` extends the border instead of filling 0. The maps come from ``pycolmap``
    (``img_from_cam``) and are cached per lens and target, so a survey computes them once.
    Downsizing by more than 2x this way aliases: reduce the photo first (``Camera.scaled``).
    """
    _check_size(a, cam)
    if target is None:
        if not cam.has_distortion:
            return a
        target = cam.pinhole()
    if target.model.upper() not in PINHOLE_MODELS:
        raise InputError(
            f"undistort_image: the target camera of {cam.name} is {target.model}; give a pinhole camera"
        )
    return _remap(a, _cached_maps("undistort", cam, target), nearest, replicate)


def distort_image(a: np.ndarray, cam: Camera, nearest: bool = True) -> np.ndarray:
    """A map of the pinhole image ``cam.pinhole()`` resampled onto the photo's pixel grid."""
    if not cam.has_distortion:
        return a
    _check_size(a, cam)
    return _remap(a, _cached_maps("distort", cam, cam.pinhole()), nearest, False)


def _check_size(a: np.ndarray, cam: Camera) -> None:
    if a.shape[:2] != (cam.height, cam.width):
        raise InputError(
            f"image of {cam.name} is {a.shape[1]}x{a.shape[0]}, its camera {cam.width}x{cam.height}; "
            "resize the camera with Camera.scaled first"
        )
