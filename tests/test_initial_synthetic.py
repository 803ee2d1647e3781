"""Initial alignment on the synthetic quick sites, seeds 0-9 (the issue's acceptance check).

The sites come from ``bim_align.synthetic.site.make_site`` (what ``generate_survey`` renders), so
no photos or SfM are needed: the as-built cloud is sampled on the as-built building surface (its
downward faces dropped: a UAV never sees them) and mapped into a random "SfM" frame.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from bim_align.align import sim3
from bim_align.align.config import InitConfig
from bim_align.align.initial import initial_alignment
from bim_align.align.sampling import sample_surface
from bim_align.io.bim import axis_vector

site_mod = pytest.importorskip("bim_align.synthetic.site")


def case(seed: int, n: int):
    site = site_mod.make_site(seed)
    bv, bf, _ = site.building.mesh()
    bim_v = bv @ site.B_from_D[:3, :3].T + site.B_from_D[:3, 3]
    B, _, _ = sample_surface(bim_v, bf, n, seed=seed)
    P, _, N = sample_surface(site.to_world(site.asbuilt_vertices), bf, 2 * n, seed=seed + 100)
    P = P[N[:, 2] > -0.5]
    rng = np.random.default_rng(seed)
    R = sim3.project_to_so3(rng.normal(size=(3, 3)))
    S = sim3.sim3_matrix(np.exp(rng.uniform(-2, 2)), R, rng.normal(size=3) * 3)
    return (
        B,
        sim3.apply(S, P),
        S @ site.bim_to_world,
        axis_vector(site.up_axis),
        R @ np.array([0.0, 0.0, 1.0]),
    )


def test_quick_sites_seeds_0_to_9_rotation_within_15_degrees():
    t0 = time.perf_counter()
    errors, scores_ok = [], []
    for seed in range(10):
        B, A, T_true, up_b, up_s = case(seed, 5000)
        res = initial_alignment(B, A, InitConfig(n_samples=5000), up_b, up_s)
        errors.append(sim3.rotation_angle_deg(res.T, T_true))
        scores_ok.append(len(res.candidates) == 24 and all(0 <= c["score"] <= 3 for c in res.candidates))
    print("rotation errors (deg):", np.round(errors, 2), f"{time.perf_counter() - t0:.1f} s")
    assert sum(e < 15.0 for e in errors) >= 9, errors
    assert all(scores_ok)


def test_up_constrained_yaw_search_beats_the_24_pca_hypotheses():
    # With the up direction known (the reconstruction's ground plane), only the yaw is searched: on
    # the benchmark's MVS clouds the 24 PCA hypotheses were 2-37 deg off, this search 0.1-5 deg.
    yaw_err, pca_err, scale_err = [], [], []
    for seed in range(10):
        B, A, T_true, up_b, up_s = case(seed, 5000)
        res = initial_alignment(B, A, InitConfig(n_samples=5000), up_b, up_s)
        assert res.method == "up_yaw" and abs(res.search["score"] - sum(res.search["ious"])) < 1e-9
        d = sim3.sim3_difference(res.T, T_true)
        yaw_err.append(d["rotation_deg"])
        scale_err.append(d["scale_ratio"] - 1.0)
        pca_err.append(sim3.rotation_angle_deg(res.candidates[res.best_index]["T"], T_true))
        # Off by switch (and without trust in the up direction): the paper's 24 candidates decide.
        off = initial_alignment(B, A, InitConfig(n_samples=5000, up_yaw_search=False), up_b, up_s)
        assert off.method == "pca24" and np.allclose(off.T, off.candidates[off.best_index]["T"])
    print(
        "yaw search (deg):",
        np.round(yaw_err, 2),
        "scale:",
        np.round(scale_err, 3),
        "24 PCA (deg):",
        np.round(pca_err, 2),
    )
    assert max(yaw_err) < 3.0, yaw_err
    assert max(abs(e) for e in scale_err) < 0.05, scale_err
    assert np.mean(yaw_err) < np.mean(pca_err)
