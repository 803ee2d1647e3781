"""M3 that removes an M1 pixel only on positive evidence (``masks.evidence_m3`` and its evidence)."""

from __future__ import annotations

import numpy as np

from bim_align.priors.masks import (
    below_plane,
    depth_off_surface,
    evidence_m3,
    free_space_votes,
    iou,
    trusted_m3,
)
from tests.helpers.geometry import look_at_camera


def _disc(shape, c, r):
    y, x = np.mgrid[: shape[0], : shape[1]]
    return (x - c[0]) ** 2 + (y - c[1]) ** 2 < r * r


def test_m0_silence_alone_never_removes_m1_but_evidence_against_the_bim_does():
    shape = (120, 160)
    truth = _disc(shape, (80, 60), 40)
    m1 = truth.copy()
    # M0 lost the facade's right part (a scaffold in front, the building cloud dropped it) and measured nothing
    # there; on the left a crane stands in front of the wall, and the dense depth saw it
    lost = np.zeros(shape, bool)
    lost[:, 95:] = True
    crane = np.zeros(shape, bool)
    crane[:, 50:56] = True
    visible = truth & ~crane
    m0 = visible & ~lost
    against = crane & truth  # the crane's depth is in front of the BIM
    m3, info = evidence_m3(m1, m1, m0, against, np.ones(shape, bool))
    assert info["m0_trusted"] and info["m0_evidence"] == 1.0 and 0 < info["m1_against"] < 0.1
    assert m3[lost & truth].all()  # kept: no evidence against the BIM there
    assert not m3[crane].any()  # removed: M0 lacks it and the depth shows something in front
    assert iou(m3, visible) > iou(m1, visible)
    # the trusted-M0 rule (M0 counts everywhere) cuts the lost facade out, below M1
    old, _ = trusted_m3(m1, m1, m0, np.ones(shape, bool), np.ones(shape, bool))
    assert iou(old, visible) < iou(m1, visible) < iou(m3, visible)
    # evidence where M0 has the pixel removes nothing (M0 saw building there)
    m3b, _ = evidence_m3(m1, m1, visible | crane, against, np.ones(shape, bool))
    assert (m3b == m1).all()


def test_an_untrusted_m0_keeps_m1_and_m2_adds_only_with_m0_and_support():
    shape = (120, 160)
    m1 = _disc(shape, (80, 60), 40)
    everywhere = np.ones(shape, bool)
    m3, info = evidence_m3(m1, m1, _disc(shape, (10, 10), 5), everywhere, everywhere)
    assert not info["m0_trusted"] and (m3 == m1).all()
    spill = np.zeros(shape, bool)
    spill[10:110, 118:135] = True
    m0 = m1 | spill
    support = np.zeros(shape, bool)
    support[:60] = True
    m3, _ = evidence_m3(m1 | spill, m1, m0, ~everywhere, support)
    assert (m3 & ~m1 == spill & ~m1 & support).all() and (m3 & ~m1).any()


def test_depth_off_surface_flags_surfaces_in_front_and_behind_only():
    hit = np.array([[True, True, True, True, False]])
    bim_z = np.array([[10.0, 10.0, 10.0, 10.0, np.inf]], np.float32)
    dense = np.array([[9.0, 10.2, 11.0, 0.0, 5.0]], np.float32)  # in front, on it, behind, no depth, no BIM
    assert depth_off_surface(hit, bim_z, dense, 0.03).tolist() == [[True, False, True, False, False]]


def test_free_space_votes_a_view_sees_through_an_empty_point_not_past_a_hidden_one():
    cam = look_at_camera("a", (0.0, -20.0, 0.0), (0.0, 0.0, 0.0), f=100.0, width=80, height=60)
    # the view's dense depth: a wall at y = 0, 20 from the camera, everywhere
    depth = np.full((60, 80), 20.0, np.float32)
    P = np.array(
        [
            [0.0, -5.0, 0.0],  # in the air in front of the wall: the ray went through it -> empty
            [1.0, 0.0, 0.5],  # on the wall -> surface
            [0.0, 5.0, 0.0],  # behind the wall: hidden, no vote
            [50.0, 0.0, 0.0],  # outside the image: no vote
        ]
    )
    empty, surface = free_space_votes(P, [(cam, depth), (cam, depth)], 0.03)
    assert empty.tolist() == [2, 0, 0, 0] and surface.tolist() == [0, 2, 0, 0]
    no_depth = np.zeros_like(depth)
    empty, surface = free_space_votes(P, [(cam, no_depth)], 0.03)
    assert not empty.any() and not surface.any()


def test_below_plane_is_under_the_ground_and_nothing_without_a_plane():
    P = np.array([[0.0, 0.0, -0.5], [0.0, 0.0, 0.5], [3.0, 1.0, -0.01]])
    assert below_plane(P, [0.0, 0.0, 1.0, 0.0]).tolist() == [True, False, True]
    assert below_plane(P, [0.0, 0.0, 1.0, 1.0]).tolist() == [False, False, False]
    assert not below_plane(P, None).any()
