"""Refined building masks (paper section 2.5): M1 from the aligned BIM, M2 with instances, M3 with M0.

M1: the BIM mesh under a stage's BIM->SfM similarity, ray cast into each SfM view through the
photo's pixel centres (open3d ``RaycastingScene``; the rays follow the camera's lens distortion, so
masks sit on the photos as taken). M2 = M1 union every instance mask with more than
``beta`` of its pixels inside M1. M3 = M2 intersect M0. Masks are PNG, 0 or 255.

Beyond the paper, for M0 without weights (the projected building cloud, whose MVS holes cover a
quarter of the building): ``photo_consistent_masks`` keeps the M1 pixels whose BIM surface point has
the same colour in this view as in the other views that see it (median over views, z-buffered), so
occluders in front of the BIM and elements the BIM has but the site has not yet built drop out.
The priors stage then takes M3 = M2 intersect (M0 where the dense stage measured a depth, the
photo-consistent mask in M0's holes). Measured on the quick benchmark surveys at the coarse pose,
seeds 0, 1, 3: IoU with the true building labels 0.877 / 0.857 / 0.849 against 0.713 / 0.718 / 0.680
for M2 intersect M0 (photo-consistency alone 0.873 / 0.831 / 0.819). Each view is compared with its
``neighbours`` only (the views that see most of its BIM surface), photos loaded on demand, so the
memory does not grow with the survey.

``trusted_m3`` changes M1 only where M0 has evidence (``trusted_m3``'s docstring): where M0 has none
M3 is M1 pixel for pixel, so superpixels that spill over the building's edge (M2 below M1) cannot pull
M3 below M1 (zoo tuning seeds 0 / 7: M3 - M1 was -0.0002 / +0.003 with M3 = M2 & M0, +0.0008 / +0.0045).

``evidence_m3`` (the surface M0's default) goes further: an M1 pixel M0 lacks is removed only on positive
evidence against the BIM there (``depth_off_surface`` in the view, ``free_space_votes`` from its
neighbours, ``below_plane``: a basement under the ground). Zoo tuning seeds 0 / 1 / 2 / 6 / 7, M3 with
trusted_m3 0.872 / 0.779 / 0.572 / 0.815 / 0.825 (seed 2 below M1's 0.577), with evidence_m3
0.876 / 0.784 / 0.578 / 0.808 / 0.825 (M1 0.871 / 0.569 / 0.577 / 0.593 / 0.820). The view's own depth
alone (no votes, no ground) lost M0's gains where M1 is wrong against the sky or the ground: 0.593 on
seed 1 (a basement), 0.645 on seed 6 (unbuilt floors).
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.priors.distortion import photo_grid
from bim_align.run_folder import atomic_file


class MeshMaskRenderer:
    """Silhouettes of one triangle mesh (already in the SfM frame) in any number of views."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        v = np.ascontiguousarray(vertices, np.float32)
        f = np.ascontiguousarray(faces, np.uint32)
        if len(f) == 0:
            raise InputError("the BIM mesh has no faces: M1 cannot be rendered")
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))

    def rays(self, cam: Camera) -> np.ndarray:
        """[H,W,6] rays through the photo's pixel centres (+0.5; lens distortion removed), origins then
        unit directions."""
        o, d = cam.rays(photo_grid(cam))
        return np.concatenate([o, d], 1).astype(np.float32).reshape(cam.height, cam.width, 6)

    def hits(self, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(mask bool HxW, z-depth float32 HxW, inf where no hit)."""
        import open3d as o3d

        rays = self.rays(cam)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        # t is along unit directions; z-depth is t times the direction's camera-z component
        dz = (rays[..., 3:] @ cam.R.T.astype(np.float32))[..., 2]
        return hit, np.where(hit, t * dz, np.inf).astype(np.float32)

    def mask(self, cam: Camera) -> np.ndarray:
        return self.hits(cam)[0]


def photo_consistent_masks(
    renderer: MeshMaskRenderer,
    cams: Sequence[Camera],
    images: Sequence[np.ndarray] | Callable[[int], np.ndarray],
    tolerance: float = 0.08,
    blur_px: int = 5,
    min_views: int = 3,
    depth_tolerance: float = 0.01,
    *,
    neighbours: int | None = None,
    views: Sequence[int] | None = None,
) -> list[np.ndarray]:
    """Per view, the M1 pixels whose BIM surface point is photo-consistent across the views.

    ``images`` are RGB (uint8 or float in [0, 1]) on each camera's photo grid, or ``images(i)`` loads
    the i-th on demand. For every pixel the BIM covers, its surface point is projected into the view
    and its ``neighbours`` (``neighbour_views``; None: all views); where that view's BIM z-buffer agrees
    (within ``depth_tolerance`` of the depth) the point is visible there and its colour is sampled from
    the image blurred by ``blur_px`` (the pose is a pixel or two off). The pixel is kept when its own
    colour is within ``tolerance`` (mean absolute RGB difference) of the median over those views, or
    when fewer than ``min_views`` see the point (nothing to compare with). Only the masks of ``views``
    (indices; None: all) are made, and only a view and its neighbours are held at a time.
    """
    if not callable(images) and len(cams) != len(images):
        raise ValueError("photo_consistent_masks: one image per camera")
    load = images if callable(images) else images.__getitem__
    near = neighbour_views(renderer, cams, len(cams) - 1 if neighbours is None else neighbours)
    cache: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()

    def view(j: int) -> tuple[np.ndarray, np.ndarray]:
        """(blurred image, BIM z-buffer) of view j, from a small cache (the survey is never all held)."""
        if j not in cache:
            cache[j] = (_blurred(load(j), cams[j], blur_px), renderer.hits(cams[j])[1])
            while len(cache) > len(near[j]) + 2:
                cache.popitem(last=False)
        cache.move_to_end(j)
        return cache[j]

    out = []
    for i in range(len(cams)) if views is None else views:
        cam = cams[i]
        hit, P = surface_points(renderer, cam)
        group = [i, *near[i]]
        cols = np.full((len(group), len(P), 3), np.nan, np.float32)
        for g, j in enumerate(group):
            img, depth = view(j)
            cj = cams[j]
            uv, z = _photo_project(cj, P)
            u = np.floor(uv[:, 0]).astype(np.int64)
            v = np.floor(uv[:, 1]).astype(np.int64)
            ok = np.isfinite(uv).all(1) & (z > 0) & (u >= 0) & (u < cj.width) & (v >= 0) & (v < cj.height)
            idx = np.flatnonzero(ok)
            idx = idx[np.abs(depth[v[idx], u[idx]] - z[idx]) < depth_tolerance * z[idx]]
            cols[g, idx] = img[v[idx], u[idx]]
        n_vis = np.isfinite(cols[..., 0]).sum(0)
        with np.errstate(all="ignore"):
            med = np.nanmedian(cols, axis=0)
        dev = np.abs(cols[0] - med).mean(1)
        m = np.zeros((cam.height, cam.width), bool)
        m[hit] = (n_vis < min_views) | (dev < tolerance)
        out.append(m)
    return out


def neighbour_views(
    renderer: MeshMaskRenderer, cams: Sequence[Camera], k: int, samples: int = 2000
) -> list[list[int]]:
    """Per view, the ``k`` other views that see most of its BIM surface (in their frame, in front).

    Ranked among the ``3 k`` nearest camera centres (so the survey's size does not enter per view);
    a sample of ``samples`` of the view's BIM surface points is projected into each candidate.
    """
    n = len(cams)
    if k >= n - 1:
        return [[j for j in range(n) if j != i] for i in range(n)]
    C = np.array([c.center for c in cams])
    rng = np.random.default_rng(0)
    out = []
    for i, cam in enumerate(cams):
        d = np.linalg.norm(C - C[i], axis=1)
        d[i] = np.inf
        cand = np.argsort(d)[: min(n - 1, 3 * k)]
        _, P = surface_points(renderer, cam, scale=min(1.0, 64 / max(cam.width, cam.height)))
        P = P[rng.choice(len(P), min(samples, len(P)), replace=False)] if len(P) else P
        seen = []
        for j in cand:
            uv, z = cams[j].project_photo(P)
            inside = (
                np.isfinite(uv).all(1)
                & (z > 0)
                & (uv[:, 0] >= 0)
                & (uv[:, 0] < cams[j].width)
                & (uv[:, 1] >= 0)
                & (uv[:, 1] < cams[j].height)
            )
            seen.append(int(inside.sum()))
        order = np.lexsort((d[cand], -np.asarray(seen)))  # most seen first, then nearest
        out.append([int(cand[o]) for o in order[:k]])
    return out


def _blurred(img: np.ndarray, cam: Camera, blur_px: int) -> np.ndarray:
    im = np.asarray(img, np.float32)
    if im.max() > 1.5:
        im = im / 255.0
    if im.shape[:2] != (cam.height, cam.width):
        raise InputError(
            f"image {cam.name} is {im.shape[1]}x{im.shape[0]}, its camera {cam.width}x{cam.height}"
        )
    if blur_px > 1:
        k = int(blur_px) | 1
        im = cv2.GaussianBlur(im, (k, k), 0)
    return im


def surface_points(
    renderer: MeshMaskRenderer, cam: Camera, scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """(hit mask HxW, [N,3] BIM surface points under the hit pixels) of a view (or of it scaled by ``scale``)."""
    if scale < 1.0:
        cam = cam.scaled(scale)
    hit, z = renderer.hits(cam)
    rays = renderer.rays(cam)
    dz = (rays[..., 3:] @ cam.R.T.astype(np.float32))[..., 2]
    P = (rays[..., :3] + rays[..., 3:] * (z / np.where(hit, dz, 1.0))[..., None])[hit]
    return hit, P.astype(np.float64)


def _photo_project(cam: Camera, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points -> (photo pixel coordinates with pixel centres at +0.5, camera z), lens distortion applied."""
    return cam.project_photo(X)


def refine_with_instances(
    m1: np.ndarray, instances: list[np.ndarray], beta: float = 0.9
) -> tuple[np.ndarray, int]:
    """M2 = M1 union the instances with more than ``beta`` of their pixels in M1; also the count kept."""
    m2 = m1.copy()
    kept = 0
    for inst in instances:
        n = int(inst.sum())
        if n and (m1 & inst).sum() > beta * n:
            m2 |= inst
            kept += 1
    return m2, kept


def refine_with_labels(m1: np.ndarray, labels: np.ndarray, beta: float = 0.9) -> tuple[np.ndarray, int]:
    """``refine_with_instances`` for a label map of disjoint segments (superpixels), in one pass."""
    lab = labels.ravel()
    n = np.bincount(lab)
    inside = np.bincount(lab, weights=m1.ravel().astype(np.float64), minlength=len(n))
    keep = (n > 0) & (inside > beta * n)
    return m1 | keep[labels], int(keep.sum())


def trusted_m3(
    m2: np.ndarray,
    m1: np.ndarray,
    m0: np.ndarray,
    evidence: np.ndarray,
    fallback: np.ndarray,
    min_agreement: float = 0.5,
    support: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """M3: M1 changed only where M0 has evidence for the change; M1 itself (or ``fallback``) elsewhere.

    A view's M0 is trusted when its IoU with M1 reaches ``min_agreement`` (a view where the building
    cloud missed the building, or covers clutter, would otherwise carve M1 up). In a trusted view an M1
    pixel is kept where M0 has it and has ``evidence`` there (the surface M0: everywhere; the projected
    cloud: where the dense stage measured a depth), else where ``fallback`` has it (all True: M1 kept;
    or photo-consistency); M2's additions to M1 (instances) count only where M0 has them and they
    have ``support`` (stereo: a dense depth there; default ``evidence``). So where M0 has no evidence
    M3 is M1 pixel for pixel, and an instance source worse than M1 cannot pull M3 below it there.
    Returns (M3, {m0_m1_iou, m0_evidence: share of M1 with evidence, m0_trusted}).
    """
    agree = iou(m0, m1)
    trusted = bool(agree >= min_agreement)
    support = evidence if support is None else support
    if trusted:
        m3 = (m1 & np.where(evidence, m0, fallback)) | (m2 & ~m1 & m0 & support)
    else:
        m3 = m1 & fallback
    n1 = int(m1.sum())
    info = {
        "m0_m1_iou": round(agree, 4),
        "m0_evidence": round(float((evidence & m1).sum() / n1), 4) if n1 else 0.0,
        "m0_trusted": trusted,
    }
    return m3, info


def depth_off_surface(
    hit: np.ndarray, bim_z: np.ndarray, dense_z: np.ndarray, tolerance: float
) -> np.ndarray:
    """The BIM's pixels where this view's dense depth (0 / non-finite = none) measured a surface more than
    ``tolerance`` (relative) in front of the BIM (an occluder) or behind it (the view sees past the BIM)."""
    d = np.asarray(dense_z, np.float32)
    ok = hit & np.isfinite(d) & (d > 0)
    return ok & (np.abs(d - bim_z) > tolerance * bim_z)


def depth_in_front_or_missing(
    hit: np.ndarray, bim_z: np.ndarray, dense_z: np.ndarray, tolerance: float
) -> np.ndarray:
    """The BIM's pixels where this view's dense depth (0 / non-finite = none) lies more than ``tolerance``
    (relative) in front of the BIM (an occluder), or where the view has no dense depth."""
    d = np.asarray(dense_z, np.float32)
    valid = np.isfinite(d) & (d > 0)
    return hit & (~valid | (d < bim_z * (1.0 - tolerance)))


def free_space_votes(
    P: np.ndarray, views: Iterable[tuple[Camera, np.ndarray]], tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """(empty, surface) vote counts per point of ``P`` [N,3] from other views' dense z-depth maps.

    A view votes 'empty' where its depth at the point's pixel lies more than ``tolerance`` (relative)
    beyond the point (its ray passed through the point: nothing there), 'surface' where the depth is
    within it; nearer depths (the point hidden) and pixels without depth do not vote."""
    empty = np.zeros(len(P), np.int32)
    surface = np.zeros(len(P), np.int32)
    for cam, depth in views:
        uv, z = cam.project_photo(P)
        u = np.floor(uv[:, 0]).astype(np.int64)
        v = np.floor(uv[:, 1]).astype(np.int64)
        ok = np.isfinite(uv).all(1) & (z > 0) & (u >= 0) & (u < cam.width) & (v >= 0) & (v < cam.height)
        d = np.zeros(len(P), np.float32)
        d[ok] = depth[v[ok], u[ok]]
        ok &= np.isfinite(d) & (d > 0)
        empty += ok & (d > z * (1.0 + tolerance))
        surface += ok & (np.abs(d - z) <= tolerance * z)
    return empty, surface


def below_plane(P: np.ndarray, plane: Sequence[float] | None) -> np.ndarray:
    """Points under the ground plane [a, b, c, d] (unit normal towards the cameras); none without a plane."""
    if plane is None or len(P) == 0:
        return np.zeros(len(P), bool)
    pl = np.asarray(plane, np.float64)
    return P @ pl[:3] + pl[3] < 0.0


def evidence_m3(
    m2: np.ndarray,
    m1: np.ndarray,
    m0: np.ndarray,
    against: np.ndarray,
    support: np.ndarray,
    min_agreement: float = 0.25,
) -> tuple[np.ndarray, dict]:
    """M3 that removes an M1 pixel only on positive evidence that the BIM is not what the view sees there.

    An M1 pixel goes where M0 lacks it *and* ``against`` holds (measured: the dense depth off the BIM's,
    another view seeing through the BIM point, the point under the ground); M0's silence alone never
    removes one, so M3 keeps M1 where the cloud has nothing to say (a facade behind a scaffold the
    building cloud lost, an MVS hole). M2's additions count where M0 has them with ``support`` (a dense
    depth). A view whose M0 agrees with M1 below ``min_agreement`` keeps M1. Returns (M3, the
    ``trusted_m3`` record, ``m0_evidence`` the share of M1 with ``support``, and ``m1_against``: the share of
    M1 with evidence against it, where it was tested: the stage tests only where M0 lacks M1)."""
    agree = iou(m0, m1)
    trusted = bool(agree >= min_agreement)
    m3 = (m1 & ~(~m0 & against)) | (m2 & ~m1 & m0 & support) if trusted else m1.copy()
    n1 = int(m1.sum())
    info = {
        "m0_m1_iou": round(agree, 4),
        "m0_evidence": round(float((support & m1).sum() / n1), 4) if n1 else 0.0,
        "m0_trusted": trusted,
        "m1_against": round(float((against & m1).sum() / n1), 4) if n1 else 0.0,
    }
    return m3, info


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    u = np.logical_or(a, b).sum()
    return 1.0 if u == 0 else float(np.logical_and(a, b).sum() / u)


def write_mask(path: str | Path, mask: np.ndarray) -> None:
    with atomic_file(path) as tmp:
        if not cv2.imwrite(str(tmp), np.where(mask, 255, 0).astype(np.uint8)):
            raise OSError(f"cannot write mask {path}")


def read_mask(path: str | Path) -> np.ndarray:
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise InputError(f"mask {path} is missing or unreadable: rerun the priors stage")
    return m > 127
