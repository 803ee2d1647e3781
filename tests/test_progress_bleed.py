"""The bleed band (issue 17): an unbuilt wall standing on a built slab is not called partial because
the slab edge's points, smeared upwards by the stereo windows, cover its lowest metre; a built wall
with only its edges in the cloud (a textureless face: holes, not free space, between) keeps its
verdict.

On the quick zoo surveys the dense cloud climbs about a metre up the plane of an unbuilt storey's
walls from the slab below, so they read ~30 % supported (partial) while the rest of them is seen
through."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.geometry import box_cloud, box_depth_maps, ring_cameras
from helpers.progress_scenes import box_statuses

from bim_align.progress.bleed import bleed_band

# name -> (lo, hi) in metres; BIM frame = SfM frame, alpha 100 cm per unit.
BOXES = {
    "Slab": ((0.0, 0.0, -0.3), (8.0, 6.0, 0.0)),
    "UnbuiltWall": ((0.0, 0.0, 0.0), (8.0, 0.3, 3.0)),  # on the slab's edge, not built
    "BuiltWall": ((0.0, 5.7, 0.0), (8.0, 6.0, 3.0)),  # on the opposite edge, built
}
SPACING = 0.15  # cloud spacing of a quick zoo survey
BLEED = ((0.0, 0.0, 0.0), (8.0, 0.3, 0.9))  # the slab edge's smear: the unbuilt wall's lowest 0.9 m


@pytest.fixture(scope="module")
def statuses() -> dict:
    cams = ring_cameras((4.0, 3.0, 1.0))
    depth = box_depth_maps(cams, [BOXES["Slab"], BOXES["BuiltWall"], BLEED])
    cloud = box_cloud([BOXES["Slab"], BOXES["BuiltWall"], BLEED])
    return {
        rule: box_statuses(BOXES, cams, depth, cloud, SPACING, bleed_band_spacings=band)
        for rule, band in (("new", 8.0), ("old", 0.0))
    }


def test_an_unbuilt_wall_on_a_built_slab_is_not_built(statuses: dict) -> None:
    old, new = statuses["old"]["UnbuiltWall"], statuses["new"]["UnbuiltWall"]
    assert old.status == "partial"  # what the rule removes: the smear supports its lowest metre
    assert new.status == "not_built"
    assert new.bleed_band_fraction > 0.2
    assert new.free_space_fraction > 0.9  # judged above the band, where every view sees through it
    assert old.bleed_band_fraction is None  # rule off: not measured


def test_built_elements_keep_their_verdicts(statuses: dict) -> None:
    for name in ("Slab", "BuiltWall"):
        assert statuses["new"][name].status == statuses["old"][name].status == "built", name


def test_a_textureless_built_wall_is_not_judged_on_its_holes() -> None:
    """A built wall with points only near its foot (a textureless face) and, above, depth maps that
    see through it on most of their pixels (stereo noise, not free space): nothing says the band's
    support is the slab's, so all of the wall counts and its verdict stays."""
    cams = ring_cameras((4.0, 3.0, 1.0))
    foot = ((0.0, 5.7, 0.0), (8.0, 6.0, 0.9))
    whole = box_depth_maps(cams, [BOXES["Slab"], BOXES["BuiltWall"]])
    open_ = box_depth_maps(cams, [BOXES["Slab"], foot])
    rng = np.random.default_rng(0)
    depth = {k: np.where(rng.random(v.shape) < 0.3, v, open_[k]) for k, v in whole.items()}
    cloud = box_cloud([BOXES["Slab"], foot])
    res = {
        band: box_statuses(BOXES, cams, depth, cloud, SPACING, bleed_band_spacings=band)["BuiltWall"]
        for band in (0.0, 8.0)
    }
    assert res[0.0].status in ("built", "partial")
    assert res[8.0].bleed_band_fraction > 0.2
    assert (res[8.0].status, res[8.0].supported_fraction) == (res[0.0].status, res[0.0].supported_fraction)
    # With the see-through condition off the band's support would be thrown away: not_built.
    off = box_statuses(
        BOXES, cams, depth, cloud, SPACING, bleed_band_spacings=8.0, bleed_clear_free_fraction=0.0
    )
    assert off["BuiltWall"].status == "not_built"


def test_bleed_band_needs_a_supported_neighbour() -> None:
    pts = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [3.0, 0.0, 0.0], [0.2, 0.0, 0.0]])
    el = np.array([0, 1, 1, 2])
    sup = np.array([True, True, True, False])
    # 0 and 1 (elements 0 and 1) are 0.5 m apart, both supported; 2 is 2.5 m from any other element;
    # 3 (unsupported) is near supported samples of 0 and 1.
    assert bleed_band(pts, el, sup, 1.0).tolist() == [True, True, False, True]
    # An unsupported neighbour bleeds nothing: with only 3 supported, 0 and 1 are in its band, 3 in none.
    assert bleed_band(pts, el, np.array([False, False, False, True]), 1.0).tolist() == [
        True,
        True,
        False,
        False,
    ]
    assert not bleed_band(pts, el, sup, 0.0).any()
