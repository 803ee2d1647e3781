"""The SfM -> BIM similarity of the final alignment (BIM units), for outputs in the BIM's own frame."""

from __future__ import annotations

import numpy as np

from bim_align.align import sim3
from bim_align.artifacts import AlignmentArtifact
from bim_align.errors import InputError


def sfm_to_bim(alignment: AlignmentArtifact) -> np.ndarray:
    """``alignment.json["sfm_to_bim"]`` when the alignment carries it, else the inverse of ``bim_to_sfm``."""
    given = getattr(alignment, "sfm_to_bim", None)
    try:
        if given is not None:
            return np.asarray(given, dtype=np.float64).reshape(4, 4)
        return sim3.invert_sim3(np.asarray(alignment.bim_to_sfm, dtype=np.float64))
    except ValueError as e:
        raise InputError(
            f"alignment.json's bim_to_sfm is not a proper similarity ({e}); re-run the alignment stages"
        ) from e
