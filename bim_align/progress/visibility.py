"""Which parts of each BIM element the registered cameras could see (ray casting, open3d).

Samples are drawn on every element's faces (area-weighted, with a floor per element). A view sees
a sample when the sample projects inside its image in front of it, the ray meets the surface no
more grazing than ``max_incidence_deg``, and the ray's first hit on the aligned BIM is a face of
the same element at the sample's own distance. The same-element test alone would pass a slab's
underside seen through its top face; the distance test rejects it.

Everything runs in the SfM frame (cameras as COLMAP returns them), on the BIM moved by the final
alignment and shifted to its centroid, because open3d casts in float32.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from bim_align.align.sampling import face_areas_normals
from bim_align.cameras import Camera
from bim_align.errors import InputError


@dataclass
class SurfaceSamples:
    points: np.ndarray
    """[S,3] sample positions (the frame of the mesh they were drawn on)."""
    normals: np.ndarray
    """[S,3] unit normals of their faces."""
    face: np.ndarray
    """[S] int64 face index."""
    element: np.ndarray
    """[S] int64 element index."""


def sample_elements(
    vertices: np.ndarray,
    faces: np.ndarray,
    face_element: np.ndarray,
    n_elements: int,
    n_samples: int,
    min_per_element: int,
    seed: int = 0,
) -> SurfaceSamples:
    """Area-weighted samples with at least ``min_per_element`` on every element that has area."""
    areas, normals = face_areas_normals(vertices, faces)
    fe = np.asarray(face_element, dtype=np.int64)
    el_area = np.bincount(fe, weights=areas, minlength=n_elements)
    total = float(el_area.sum())
    if not np.isfinite(total) or total <= 0:
        raise InputError("the BIM mesh has no surface area (all faces degenerate); check the BIM file")
    counts = np.where(el_area > 0, np.maximum(min_per_element, np.round(n_samples * el_area / total)), 0)
    counts = counts.astype(np.int64)
    # Faces grouped by element along one cumulative-area axis: a sample of element e is a uniform
    # position inside e's stretch of it, so one searchsorted picks every face, area-weighted.
    order = np.argsort(fe, kind="stable")
    cdf = np.cumsum(areas[order])
    start = np.concatenate([[0.0], np.cumsum(el_area)])[:-1]
    rng = np.random.default_rng(seed)
    el = np.repeat(np.arange(n_elements), counts)
    target = start[el] + rng.random(len(el)) * el_area[el]
    pos = np.minimum(np.searchsorted(cdf, target, side="right"), len(order) - 1)
    face = order[pos]
    r1 = np.sqrt(rng.random(len(el)))
    r2 = rng.random(len(el))
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)[face]]
    pts = (
        (1 - r1)[:, None] * tri[:, 0] + (r1 * (1 - r2))[:, None] * tri[:, 1] + (r1 * r2)[:, None] * tri[:, 2]
    )
    return SurfaceSamples(pts, normals[face], face.astype(np.int64), fe[face])


class ElementRaycaster:
    """First-hit face of rays on an element-tagged mesh (open3d, shifted to the centroid for float32)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        import open3d as o3d

        V = np.asarray(vertices, dtype=np.float64)
        self.shift = V.mean(0)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(
            o3d.core.Tensor((V - self.shift).astype(np.float32)),
            o3d.core.Tensor(np.asarray(faces, dtype=np.uint32)),
        )
        self.invalid = int(o3d.t.geometry.RaycastingScene.INVALID_ID)

    def first_hits(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance [N] (inf on a miss), face index [N] (-1 on a miss)) for unit directions."""
        import open3d as o3d

        rays = np.concatenate([origins - self.shift, dirs], axis=1).astype(np.float32)
        ans = self.scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy().astype(np.float64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        miss = (prim == self.invalid) | ~np.isfinite(t)
        prim[miss] = -1
        t[miss] = np.inf
        return t, prim

    def closest(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(closest surface point [N,3], face index [N]) of query points."""
        import open3d as o3d

        q = (np.asarray(points, dtype=np.float64) - self.shift).astype(np.float32)
        ans = self.scene.compute_closest_points(o3d.core.Tensor(q))
        return (
            ans["points"].numpy().astype(np.float64) + self.shift,
            ans["primitive_ids"].numpy().astype(np.int64),
        )


@dataclass
class Observations:
    """Per sample: how many views see it, and what their depth maps say there."""

    views: np.ndarray
    """[S] views that see the sample (in the image, not too grazing, first hit on it)."""
    agree: np.ndarray
    """[S] of those, views whose depth map puts a surface at the sample (within the tolerance)."""
    beyond: np.ndarray
    """[S] views whose depth map sees past the sample: free space where the element should be."""
    edge: np.ndarray
    """[S] of the seeing views, those in which the sample lies within the probe distance of a silhouette
    of the BIM (``silhouette_probes``); zeros when no probe was asked for."""


DepthLookup = Callable[[str], "np.ndarray | None"]
"""Image name -> its z-depth map at the camera's resolution (0 or non-finite: no depth), or None."""


def observe(
    samples: SurfaceSamples,
    cameras: Iterable[Camera],
    caster: ElementRaycaster,
    face_element: np.ndarray,
    max_incidence_deg: float,
    hit_tolerance_rel: float,
    depth: DepthLookup | None = None,
    depth_tolerance: float = 0.0,
    probe: float = 0.0,
) -> Observations:
    """Which cameras see each sample and, with per-view depth maps, whether the survey saw a surface
    there (within ``depth_tolerance``), past it (free space) or neither (a hole, or an occluder
    that is not in the BIM). With ``probe`` > 0, also in how many of those views the sample lies
    within ``probe`` (SfM units, across the view) of a silhouette of the BIM (``silhouette_probes``).
    Samples, cameras and depths in the caster's frame."""
    fe = np.asarray(face_element, dtype=np.int64)
    cos_min = float(np.cos(np.radians(max_incidence_deg)))
    n = len(samples.points)
    views, agree, beyond, edge = (np.zeros(n, dtype=np.int64) for _ in range(4))
    for cam in cameras:
        # Pinhole projection for the in-image test: lens distortion moves samples by a few pixels at
        # the border, which only shifts which border samples count.
        uv, z = cam.project(samples.points)
        ok = (z > 0) & np.isfinite(uv).all(1)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] < cam.height)
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            continue
        d = samples.points[idx] - cam.center
        dist = np.linalg.norm(d, axis=1)
        d /= dist[:, None]
        # |cos|: BIM normals are not reliably outward; a back face fails the first-hit test anyway.
        facing = np.abs(np.einsum("ij,ij->i", d, samples.normals[idx])) >= cos_min
        idx, d, dist = idx[facing], d[facing], dist[facing]
        if len(idx) == 0:
            continue
        t, prim = caster.first_hits(np.repeat(cam.center[None], len(idx), axis=0), d)
        same = (prim >= 0) & (fe[np.maximum(prim, 0)] == samples.element[idx])
        seen = idx[same & (t >= dist * (1.0 - hit_tolerance_rel))]
        views[seen] += 1
        D = depth(cam.name) if depth is not None else None
        if probe > 0 and len(seen):
            edge[seen[silhouette_probes(caster, cam, samples.points[seen], probe)]] += 1
        if D is None or len(seen) == 0:
            continue
        col = np.clip(uv[seen, 0].astype(np.int64), 0, D.shape[1] - 1)
        row = np.clip(uv[seen, 1].astype(np.int64), 0, D.shape[0] - 1)
        dz = np.asarray(D[row, col], dtype=np.float64)
        valid = np.isfinite(dz) & (dz > 0)
        agree[seen[valid & (np.abs(dz - z[seen]) <= depth_tolerance)]] += 1
        beyond[seen[valid & (dz > z[seen] + depth_tolerance)]] += 1
    return Observations(views, agree, beyond, edge)


SILHOUETTE_SLACK = 2.0
"""A probe ray meeting the BIM this many probe distances beyond the moved point has passed a silhouette;
less is a surface tilted up to about 63 degrees, or a crease."""


def silhouette_probes(caster: ElementRaycaster, cam: Camera, points: np.ndarray, probe: float) -> np.ndarray:
    """[N] True where a point seen by ``cam`` lies within ``probe`` of a silhouette of the BIM in that view.

    Four rays are cast from the camera through the points moved by ``probe`` right, left, up and down
    in the image plane. A ray that misses the BIM, or meets it more than ``SILHOUETTE_SLACK`` probe
    distances beyond the moved point, passes the element's silhouette onto what lies behind it: there a
    stereo window of about ``probe`` straddles both and takes the depth of whichever has more texture,
    so a built column a few pixels wide reads as free space as often as an unbuilt one does. (A nearer
    surface beside the point can hide it from stereo, not make it look seen through.) The ground is
    not in the BIM, so the foot of an element counts too; clearing it with the view's depth map was
    measured and called 3 more built columns not_built over the 16 tuning sites.
    """
    P = np.asarray(points, dtype=np.float64)
    if len(P) == 0:
        return np.zeros(0, dtype=bool)
    right, down = cam.R[0], cam.R[1]
    offsets = probe * np.stack([right, -right, down, -down])
    Q = (P[None, :, :] + offsets[:, None, :]).reshape(-1, 3)
    d = Q - cam.center
    dist = np.linalg.norm(d, axis=1)
    t, _ = caster.first_hits(np.repeat(cam.center[None], len(Q), axis=0), d / dist[:, None])
    jump = ~np.isfinite(t) | (t > dist + SILHOUETTE_SLACK * probe)
    return jump.reshape(4, len(P)).any(0)
