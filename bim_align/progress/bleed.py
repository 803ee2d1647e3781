"""Which surface samples lie in the band where a standing neighbour's points bleed onto them.

Dense stereo matches windows several pixels wide, so a standing element's edge is smeared across
the image by about half a window: on the quick zoo surveys the points of a slab's edge climb up to
about a metre into the plane of the wall above it. Where that wall is not built, its lowest metre
still reads as supported, by points that are the slab's (their closest BIM face is the wall's, so
the per-element support test cannot tell). The indistinct rule (``indistinct``) covers neighbours
within the support tolerance; this band is wider and only exists next to a neighbour that is itself
supported (an unbuilt neighbour bleeds nothing).

The stage (``assess._judged_counts``) then judges an element that is not thin on its samples outside
the band when enough of its observations lie there (``progress.bleed_min_clear_fraction``) and most of
those are seen through (``progress.bleed_clear_free_fraction``: the surface beyond the smear is seen
to be empty), else on all of them, as before.
"""

from __future__ import annotations

import numpy as np

from bim_align.progress.indistinct import near_other_element


def bleed_band(points: np.ndarray, element: np.ndarray, supported: np.ndarray, radius: float) -> np.ndarray:
    """[S] True where a supported sample of another element lies within ``radius`` of the sample.

    ``points`` [S,3] (visible surface samples), their ``element`` index [S] and ``supported`` flags [S].
    """
    P = np.asarray(points, dtype=np.float64)
    el = np.asarray(element, dtype=np.int64)
    sup = np.asarray(supported, dtype=bool)
    return near_other_element(P, el, P[sup], el[sup], radius)
