"""Area-weighted surface sampling."""

from __future__ import annotations

import numpy as np
import pytest

from bim_align.align.sampling import sample_surface
from bim_align.errors import InputError


def test_samples_lie_on_faces_with_area_proportional_counts():
    # Two unit-normal squares, one with 9x the area of the other.
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [5, 0, 0], [8, 0, 0], [8, 3, 0], [5, 3, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    P, fi, N = sample_surface(V, F, 20000, seed=0)
    big = np.isin(fi, [2, 3])
    assert big.mean() == pytest.approx(0.9, abs=0.01)
    assert np.allclose(P[:, 2], 0) and np.allclose(N, [0, 0, 1])
    inside_small = (P[~big, 0] >= 0) & (P[~big, 0] <= 1) & (P[~big, 1] >= 0) & (P[~big, 1] <= 1)
    assert inside_small.all()
    # Uniform inside a face: the mean of the big square's samples is its centre.
    np.testing.assert_allclose(P[big, :2].mean(0), [6.5, 1.5], atol=0.05)
    # Seeded: same seed, same points; another seed, others.
    np.testing.assert_array_equal(sample_surface(V, F, 100, seed=3)[0], sample_surface(V, F, 100, seed=3)[0])
    assert not np.allclose(sample_surface(V, F, 100, seed=3)[0], sample_surface(V, F, 100, seed=4)[0])


def test_degenerate_mesh_is_an_input_error():
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]])
    with pytest.raises(InputError):
        sample_surface(V, np.array([[0, 1, 2]]), 10)
