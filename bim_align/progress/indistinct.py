"""Which surface samples lie too close to another element for their support to be the element's own.

A support test accepts any as-built point within the tolerance of a sample. Where another element's
surface lies within that tolerance too, the point may well be that neighbour's (its noise, or the
dense stage bleeding past its edge), so support there says nothing about the sample's own element:
a missing mortar bed under a standing block, or a short block between two standing ones, reads as
built. Such a sample is *indistinct*; an element with no distinct visible sample gets no positive
verdict. Lack of support is still evidence of absence there (a neighbour's points can fake support,
not take it away), so the rule demotes only built/partial/deviating verdicts (``status.judge``).
"""

from __future__ import annotations

import numpy as np

from bim_align.align.sampling import face_areas_normals
from bim_align.progress.visibility import sample_elements


def distinct_samples(
    points: np.ndarray,
    element: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    face_element: np.ndarray,
    n_elements: int,
    radius: float,
    max_surface_samples: int,
    seed: int = 0,
) -> np.ndarray:
    """[S] True where no other element's surface lies within ``radius`` of the sample.

    The other elements' surfaces are represented by a fine area-weighted sampling, about ``radius``/3
    apart (at most ``max_surface_samples`` points), so a distance is measured to within that spacing.
    ``points`` [S,3] with their element index [S]; the mesh in the same frame.
    """
    P = np.asarray(points, dtype=np.float64)
    if len(P) == 0 or radius <= 0:
        return np.ones(len(P), dtype=bool)
    area = float(face_areas_normals(vertices, faces)[0].sum())
    n_fine = int(np.clip(np.ceil(area / (radius / 3.0) ** 2), 1_000, max_surface_samples))
    fine = sample_elements(vertices, faces, face_element, n_elements, n_fine, 1, seed)
    return ~near_other_element(P, element, fine.points, fine.element, radius)


def near_other_element(
    points: np.ndarray, element: np.ndarray, ref_points: np.ndarray, ref_element: np.ndarray, radius: float
) -> np.ndarray:
    """[N] True where a reference point of another element than the point's own lies within ``radius``.

    ``points`` [N,3] with their ``element`` index [N]; ``ref_points`` [M,3] with ``ref_element`` [M].
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points, dtype=np.float64)
    own = np.asarray(element, dtype=np.int64)
    ref_el = np.asarray(ref_element, dtype=np.int64)
    if len(P) == 0 or len(ref_el) == 0 or radius <= 0:
        return np.zeros(len(P), dtype=bool)
    hits = cKDTree(np.asarray(ref_points, dtype=np.float64)).query_ball_point(P, radius)
    counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=len(hits))
    if counts.sum() == 0:
        return np.zeros(len(P), dtype=bool)
    owner = np.repeat(np.arange(len(P)), counts)
    other = ref_el[np.concatenate([np.asarray(h, dtype=np.int64) for h in hits if h])] != own[owner]
    return np.bincount(owner[other], minlength=len(P)) > 0
