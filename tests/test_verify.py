"""Verification of a BIM pose against what the cameras saw (bim_align.align.verify)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.alignment_cases import facade_case, site_case, turned

from bim_align.align import sim3
from bim_align.align.config import InitConfig, VerifyConfig
from bim_align.align.initial import yaw_hypotheses
from bim_align.align.sampling import sample_surface
from bim_align.align.verify import (
    BimDepth,
    block_depth,
    build_evidence,
    select_views,
    verify_pose,
    view_consistency,
    visible_samples,
)


@pytest.fixture(scope="module")
def seed0():
    c = site_case(0)
    cfg = VerifyConfig()
    return (
        c,
        build_evidence(c.cameras, c.building, cfg, c.depth, ground_plane=c.ground),
        BimDepth(c.vertices, c.faces),
    )


def test_block_depth_keeps_valid_medians_and_leaves_holes_empty():
    z = np.zeros((8, 8), np.float32)
    z[:4, :4] = 2.0
    z[:4, 4:] = np.array([1.0, 3.0, 3.0, 0.0])  # medians of valid values only
    out = block_depth(z, 2, 2)
    assert out[0, 0] == 2.0 and out[0, 1] == 3.0
    assert out[1, 0] == 0.0 and out[1, 1] == 0.0  # all-hole blocks stay unmeasured


def test_select_views_spreads_over_the_centres(seed0):
    c, _, _ = seed0
    names = select_views(c.cameras, 6)
    C = np.array([c.cameras[n].center for n in names])
    d = np.linalg.norm(C[:, None] - C[None], axis=-1)[np.triu_indices(6, 1)]
    all_c = np.array([cam.center for cam in c.cameras.values()])
    # farther apart than six consecutive cameras of the orbit
    consecutive = np.linalg.norm(all_c[:6, None] - all_c[None, :6], axis=-1)[np.triu_indices(6, 1)]
    assert len(set(names)) == 6 and d.min() > consecutive.min()


def test_the_true_pose_explains_the_depth_and_wrong_ones_do_not(seed0):
    c, ev, bim = seed0
    cfg = VerifyConfig()
    ctr, up = c.building.mean(0), c.ground[:3]
    side = np.cross(up, [1.0, 0, 0])
    true = verify_pose(ev, bim, c.T_true, cfg)
    assert (
        true["support"] > 0.7
        and true["violation"] < 0.1
        and true["front"] > 0.99
        and true["silhouette"] > 0.8
    )
    wrong = {
        "yaw 5": turned(c.T_true, 5, up, ctr),
        "tilt 5": turned(c.T_true, 5, side, ctr),
        "yaw 20": turned(c.T_true, 20, up, ctr),
        "yaw 90": turned(c.T_true, 90, up, ctr),
        "yaw 180": turned(c.T_true, 180, up, ctr),
        "upside down": turned(c.T_true, 180, side, ctr),
        "scale 0.9": sim3.sim3_matrix(0.9, np.eye(3), 0.1 * ctr) @ c.T_true,
        "scale 1.1": sim3.sim3_matrix(1.1, np.eye(3), -0.1 * ctr) @ c.T_true,
    }
    for name, T in wrong.items():
        terms = verify_pose(ev, bim, T, cfg)
        assert terms["score"] < true["score"] - 0.25, (name, terms)
    # bigger errors explain less
    s = [verify_pose(ev, bim, turned(c.T_true, d, up, ctr), cfg)["score"] for d in (0, 2, 5, 20)]
    assert s == sorted(s, reverse=True)
    # the BIM in front of what the cameras saw through is a violation
    assert verify_pose(ev, bim, wrong["upside down"], cfg)["violation"] > 0.3


def test_a_facade_seen_from_behind_is_told_apart_by_the_depth_verification():
    c = facade_case()
    cfg = InitConfig(n_samples=4000)
    ev = build_evidence(c.cameras, c.building, cfg.verify, c.depth, ground_plane=c.ground)
    bim = BimDepth(c.vertices, c.faces)
    B = sample_surface(c.vertices, c.faces, 4000, seed=0)[0]
    # The up-consistent hypotheses of the footprint search: the front and its 180-degree twin score
    # (almost) the same footprints, which therefore cannot choose between them.
    hyps = yaw_hypotheses(B, c.building[:4000], 0.01, np.array([0.0, 0.0, 1.0]), c.ground[:3], cfg)
    err = [sim3.rotation_angle_deg(h["T"], c.T_true) for h in hyps]
    front = hyps[int(np.argmin(err))]
    back = min(hyps, key=lambda h: abs(sim3.rotation_angle_deg(h["T"], c.T_true) - 180.0))
    assert min(err) < 3.0 and abs(sim3.rotation_angle_deg(back["T"], c.T_true) - 180.0) < 3.0
    assert abs(front["score"] - back["score"]) < 0.1 * front["score"]
    t_front, t_back = (
        verify_pose(ev, bim, front["T"], cfg.verify),
        verify_pose(ev, bim, back["T"], cfg.verify),
    )
    assert t_front["front"] > 0.95 and t_back["front"] < 0.1  # the cameras see the back of its faces
    assert t_front["score"] > t_back["score"] + 0.5


def test_basement_samples_are_not_visible_and_the_roof_is():
    c = site_case(1, basement=6.0)
    cfg = VerifyConfig()
    ev = build_evidence(c.cameras, c.building, cfg, c.depth, ground_plane=c.ground)
    bim = BimDepth(c.vertices, c.faces)
    P, _, N = sample_surface(c.vertices, c.faces, 6000, seed=0)
    seen = visible_samples(ev, bim, c.T_true, P, N)
    h = sim3.apply(c.T_true, P) @ c.ground[:3] + c.ground[3]  # height above the as-built ground
    n_up = sim3.apply_rotation(c.T_true, N) @ c.ground[:3]
    below = h < -0.02 * ev.scale
    roof = (n_up > 0.9) & (h > np.percentile(h[h > 0], 80))  # the upper slabs' tops
    assert below.sum() > 500 and seen[below].mean() < 0.02
    assert seen[roof].mean() > 0.9
    assert 0.2 < seen.mean() < 0.8  # inner faces, undersides and slab tops under the next storey are hidden


def test_clutter_in_front_of_the_bim_is_counted_as_occluded_not_scored(seed0):
    """Something the cameras saw in front of the BIM (a scaffold in the photos) raises ``occluded``; it is
    not free space seen through, so the violation term does not count it."""
    c, ev, bim = seed0
    cfg = VerifyConfig()
    clean = verify_pose(ev, bim, c.T_true, cfg)
    r, _ = bim.cast(c.T_true, ev.origins, ev.dirs)
    front = np.isfinite(r) & (ev.observed > 0) & (ev.view % 2 == 0)  # half the views see a screen 20 % nearer
    ev2 = build_evidence(c.cameras, c.building, cfg, c.depth, ground_plane=c.ground)
    ev2.observed = np.where(front, 0.8 * r, ev.observed)
    ev2.building = ev.building
    cluttered = verify_pose(ev2, bim, c.T_true, cfg)
    share = front.sum() / max(1, (np.isfinite(r) & (ev.observed > 0)).sum())
    assert cluttered["occluded"] >= clean["occluded"] + 0.8 * share
    assert clean["occluded"] < cfg.max_occluded < cluttered["occluded"]
    assert cluttered["violation"] <= clean["violation"] + 1e-9


def test_view_consistency_says_whether_every_view_prefers_a_pose(seed0):
    c, ev, bim = seed0
    cfg = VerifyConfig()
    up, ctr = c.ground[:3], c.building.mean(0)
    twin = turned(c.T_true, 180, up, ctr)
    better = view_consistency(ev, bim, c.T_true, twin, cfg)
    assert better["views"] == len(ev.cameras) == cfg.views
    assert better["wins"] == better["views"] and better["t"] > 3.0 and better["mean"] > 0.1
    worse = view_consistency(ev, bim, twin, c.T_true, cfg)  # the comparison is antisymmetric
    assert worse["wins"] == 0 and worse["t"] == pytest.approx(-better["t"]) and worse["t"] < -3.0
    same = view_consistency(ev, bim, c.T_true, c.T_true, cfg)
    assert same["mean"] == 0.0 and same["wins"] == 0 and same["t"] == 0.0
    # a pose two degrees off explains most views worse, not just the pooled evidence
    near = view_consistency(ev, bim, c.T_true, turned(c.T_true, 2.0, up, ctr), cfg)
    assert near["mean"] > 0 and near["wins"] == near["views"] and near["t"] > 3.0
