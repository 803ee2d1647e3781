"""Thin elements (issue 17): a built column a few cloud spacings wide, which the dense stage mostly lost
and saw past, is not called not_built; an unbuilt one that every view sees clearly through still is.

Stereo windows straddling a column a few pixels wide take the depth of what lies behind it, so on the
quick zoo surveys built columns read "seen through" on 20-60 % of their surface (the false not_built
of the tuning runs) and unbuilt ones on 65-95 %. The silhouette probe tells thin elements from wide
ones by the BIM's own geometry in each view."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.geometry import box_cloud, box_depth_maps, element_boxes, ring_cameras
from helpers.progress_scenes import box_statuses

from bim_align.cameras import Camera
from bim_align.geometry import look_at
from bim_align.progress.config import ProgressConfig
from bim_align.progress.status import judge
from bim_align.progress.visibility import ElementRaycaster, silhouette_probes
from bim_align.synthetic.trajectory import intrinsics

# name -> (lo, hi) in metres; BIM frame = SfM frame, alpha 100 cm per unit.
BOXES = {
    "Wall": ((0.0, 0.0, 0.0), (8.0, 0.3, 3.0)),
    "BuiltColumn": ((2.0, 4.0, 0.0), (2.5, 4.5, 3.0)),
    "UnbuiltColumn": ((6.0, 4.0, 0.0), (6.5, 4.5, 3.0)),
}
SPACING = 0.15  # the survey's resolution: 15 cm between cloud points, as on a quick zoo survey


@pytest.fixture(scope="module")
def statuses() -> dict:
    cams = ring_cameras((4.0, 2.5, 1.5))
    # What the dense stage kept of the built column: depth on its bottom half (the rest seen past, as
    # stereo does on a column three spacings wide) and no fused point (filtered); nothing of the other.
    col_lo, col_hi = BOXES["BuiltColumn"]
    kept_depth = (col_lo, (col_hi[0], col_hi[1], 1.5))
    depth = box_depth_maps(cams, [BOXES["Wall"], kept_depth])
    cloud = box_cloud([BOXES["Wall"]])
    return {
        rule: box_statuses(BOXES, cams, depth, cloud, SPACING, silhouette_probe_spacings=probe)
        for rule, probe in (("new", 2.0), ("old", 0.0))
    }


def test_a_thin_built_column_the_dense_stage_lost_is_not_called_not_built(statuses: dict) -> None:
    old, new = statuses["old"]["BuiltColumn"], statuses["new"]["BuiltColumn"]
    assert old.status == "not_built"  # the false alarm the rule removes
    assert 0.3 < new.free_space_fraction < 0.6
    assert new.silhouette_fraction >= 0.5
    assert (new.status, new.reason) == ("not_visible", "thin")


def test_an_unbuilt_thin_column_seen_through_stays_not_built(statuses: dict) -> None:
    new = statuses["new"]["UnbuiltColumn"]
    assert new.free_space_fraction >= 0.6
    assert new.silhouette_fraction >= 0.5
    assert (new.status, new.reason) == ("not_built", None)
    assert statuses["old"]["UnbuiltColumn"].status == "not_built"


def test_a_wide_element_is_not_thin(statuses: dict) -> None:
    wall = statuses["new"]["Wall"]
    assert wall.status == "built"
    assert wall.silhouette_fraction < 0.5
    assert statuses["old"]["Wall"].silhouette_fraction is None  # probe off: not measured


def test_silhouette_probes_find_the_depth_edges() -> None:
    V, F, _ = element_boxes([BOXES["Wall"], BOXES["BuiltColumn"]])
    caster = ElementRaycaster(V, F)
    cam = Camera(
        "c.jpg",
        intrinsics(200, 150, 60.0),
        look_at(np.array([4.0, -14.0, 1.5]), np.array([4.0, 0.0, 1.5])),
        200,
        150,
    )
    pts = np.array(
        [
            [4.0, 0.0, 1.5],  # the wall's middle, facing the camera: 4 m from any edge
            [7.8, 0.0, 1.5],  # 20 cm from the wall's end
            [4.0, 0.0, 2.9],  # 10 cm under its top
        ]
    )
    assert silhouette_probes(caster, cam, pts, 0.4).tolist() == [False, True, True]
    assert silhouette_probes(caster, cam, pts, 0.05).tolist() == [False, False, False]
    # The wall's foot: the probe below misses the BIM (the ground is not in it).
    assert silhouette_probes(caster, cam, np.array([[4.0, 0.0, 0.1]]), 0.4).tolist() == [True]
    # The column seen past the wall's end from the side: every point of its face is next to an edge.
    side = Camera(
        "s.jpg",
        intrinsics(200, 150, 60.0),
        look_at(np.array([2.25, 18.0, 1.5]), np.array([2.25, 4.0, 1.5])),
        200,
        150,
    )
    face = np.array([[2.1, 4.5, 1.0], [2.25, 4.5, 1.5], [2.4, 4.5, 2.0]])
    assert silhouette_probes(caster, side, face, 0.4).all()


def test_judge_thin_rules() -> None:
    cfg = ProgressConfig()
    # thin, unsupported, seen through on 70 % of it: not built
    assert judge(0.6, 100, 0.05, 0.7, None, 0, 1.0, cfg, silhouette_fraction=0.8) == ("not_built", None)
    # thin, unsupported, seen through on 40 %: no verdict
    assert judge(0.6, 100, 0.05, 0.4, None, 0, 1.0, cfg, silhouette_fraction=0.8) == ("not_visible", "thin")
    # thin and half supported: no partial verdict
    assert judge(0.6, 100, 0.3, 0.4, None, 0, 1.0, cfg, silhouette_fraction=0.8) == ("not_visible", "thin")
    # thin and supported: built
    assert judge(0.6, 100, 0.8, 0.1, None, 0, 1.0, cfg, silhouette_fraction=0.8) == ("built", None)
    # not thin: the rules before
    assert judge(0.6, 100, 0.05, 0.4, None, 0, 1.0, cfg, silhouette_fraction=0.2) == ("not_built", None)
    assert judge(0.6, 100, 0.3, 0.4, None, 0, 1.0, cfg, silhouette_fraction=0.2) == ("partial", None)
    assert judge(0.6, 100, 0.05, 0.4, None, 0, 1.0, cfg) == ("not_built", None)
