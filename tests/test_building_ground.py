"""Ground removal agrees with the cameras' gravity (issue 14): a plane tilted away from it is not
removed as ground, and a level ground is still found from a one-sided, pitched facade survey."""

from __future__ import annotations

import numpy as np

from bim_align.geometry import camera_up, look_at, median_spacing
from bim_align.reconstruct.building import find_ground_plane, gravity_up, segment_building
from bim_align.reconstruct.config import BuildingConfig

SP = 0.1


def _grid(a0, a1, b0, b1) -> np.ndarray:
    A, B = np.meshgrid(np.arange(a0, a1, SP), np.arange(b0, b1, SP))
    return np.c_[A.ravel(), B.ravel()]


def _orbit(n: int = 12, radius: float = 20.0, height: float = 14.0, arc: float = 2 * np.pi, target=(0, 0, 0)):
    centers, rots = [], []
    for a in np.linspace(0, arc, n, endpoint=arc < 2 * np.pi):
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        centers.append(c)
        rots.append(look_at(c, np.asarray(target, float))[:3, :3])  # level horizon, pitched down
    return np.array(centers), np.array(rots)


def _box(lo, hi) -> np.ndarray:
    out = []
    for y in (lo[1], hi[1]):
        w = _grid(lo[0], hi[0], lo[2], hi[2])
        out.append(np.c_[w[:, 0], np.full(len(w), y), w[:, 1]])
    for x in (lo[0], hi[0]):
        w = _grid(lo[1], hi[1], lo[2], hi[2])
        out.append(np.c_[np.full(len(w), x), w[:, 0], w[:, 1]])
    return np.concatenate(out)


def tilted_slab_scene(tilt_deg: float = 24.0):
    """A large plane 24 degrees off level (what a real facade survey offered as 'ground'), with a box
    standing on it, under level cameras on an orbit. Returns (points, is_slab, centers, rotations)."""
    rng = np.random.default_rng(1)
    g = _grid(-10, 10, -10, 10)
    t = np.tan(np.radians(tilt_deg))
    slab = np.c_[g, g[:, 1] * t]
    box = _box(np.array([-2.0, -2.0, 0.2]), np.array([2.0, 2.0, 5.0]))
    box = box[box[:, 2] > box[:, 1] * t + 0.2]  # above the slab
    P = np.concatenate([slab, box]) + rng.normal(0, 0.005, (len(slab) + len(box), 3))
    centers, rots = _orbit()
    return P, np.r_[np.ones(len(slab), bool), np.zeros(len(box), bool)], centers, rots


def test_a_plane_tilted_from_the_cameras_up_is_not_removed_as_ground():
    P, is_slab, centers, rots = tilted_slab_scene(24.0)
    up, source = gravity_up(centers, rots)
    assert np.degrees(np.arccos(up @ [0, 0, 1])) < 1.0, source
    dist = 3 * median_spacing(P)
    plane, info = find_ground_plane(P, centers, up, dist, BuildingConfig())
    assert plane is None
    assert "tilted 24" in info["ground_rejected"], info
    seg = segment_building(
        P, np.full((len(P), 3), 128, np.uint8), centers, rots, BuildingConfig(smooth_neighbors=0)
    )
    assert seg.ground_plane is None and seg.info["ground_points_removed"] == 0
    assert "ground_rejected" in seg.info
    assert len(seg.points) > 0.9 * is_slab.sum()  # the slab's points are still there
    # The old 50-degree tolerance took the slab for the ground.
    plane_old, _ = find_ground_plane(P, centers, up, dist, BuildingConfig(ground_max_tilt_deg=50))
    assert plane_old is not None and abs(np.degrees(np.arccos(abs(plane_old[2]))) - 24.0) < 1.0


def test_level_ground_found_from_a_pitched_one_sided_facade_survey():
    """Cameras on a 60-degree arc, all pitched down at the building: their mean image-up leans far
    from gravity, the level-horizon estimate does not, and the level ground is removed."""
    rng = np.random.default_rng(2)
    g = _grid(-12, 12, -12, 12)
    ground = np.c_[g, np.zeros(len(g))]
    box = _box(np.array([-3.0, -3.0, 0.1]), np.array([3.0, 3.0, 6.0]))
    P = np.concatenate([ground, box]) + rng.normal(0, 0.005, (len(ground) + len(box), 3))
    centers, rots = _orbit(n=8, radius=18.0, height=12.0, arc=np.radians(60))
    mean_up = camera_up(rots)
    assert np.degrees(np.arccos(mean_up @ [0, 0, 1])) > 15.0  # the mean image-up would reject the ground
    seg = segment_building(
        P, np.full((len(P), 3), 128, np.uint8), centers, rots, BuildingConfig(smooth_neighbors=0)
    )
    assert seg.ground_plane is not None, seg.info
    assert seg.info["ground_tilt_deg"] < 2.0
    assert seg.info["ground_points_removed"] > 0.9 * len(ground)
    assert seg.points[:, 2].min() > 0.05  # no ground point kept as building


def test_the_grounds_own_noise_is_ground_not_the_building():
    """A wide, noisy ground (MVS at 320 px: the scale survey's ground noise was 2.4 point spacings, and
    it held 87 % of the points) around a small building. Cut at 3 spacings from a RANSAC plane 0.7 deg
    off level (open3d's, unrefined), the ground's upper noise band on one side was the largest DBSCAN
    cluster and was taken for the building (N = 100 scale run, issue 16). The plane is now refitted to
    its inliers (level within 0.2 deg here), and the band measured from the points below the plane
    removes the noise and gives the wall's base back."""
    rng = np.random.default_rng(3)
    g = _grid(-15, 15, -15, 15) + rng.uniform(-SP / 2, SP / 2, (len(_grid(-15, 15, -15, 15)), 2))
    ground = np.c_[g, rng.normal(0, 0.3, len(g))]  # 2.3 spacings
    box = _box(np.array([-2.0, -2.0, 0.0]), np.array([2.0, 2.0, 4.0]))
    box = box + rng.normal(0, 0.01, box.shape)
    P = np.concatenate([ground, box])
    centers, rots = _orbit(radius=18.0, height=12.0)
    C = np.full((len(P), 3), 128, np.uint8)

    def box_share(seg) -> float:
        q = seg.points
        return float(((np.abs(q[:, :2]).max(1) < 2.2) & (q[:, 2] > 0.5)).mean())

    old = segment_building(P, C, centers, rots, BuildingConfig(smooth_neighbors=0, ground_noise_sigmas=0))
    new = segment_building(P, C, centers, rots, BuildingConfig(smooth_neighbors=0))
    assert new.info["ground_tilt_deg"] < 0.2, new.info
    assert old.info["ground_band_added"] == 0 and new.info["ground_band_added"] > 0
    assert box_share(new) > 0.95, new.info
    lo, hi = np.asarray(new.info["building_bbox"])
    assert np.all(np.abs(lo[:2]) < 2.5) and np.all(np.abs(hi[:2]) < 2.5)  # a cell of slack
    assert hi[2] > 3.8
    # The band's points over the footprint (the wall's base, 3 spacings to 2 sigmas up) rejoin it; the
    # ground's noise beside the walls does not.
    assert new.info["ground_band_added"] > 0 and lo[2] < 0.5 < new.info["ground_band"]
    assert (np.abs(new.points[:, :2]).max(1) < 2.3).mean() > 0.99
    sigma = new.info["ground_noise_sigma"]
    assert 0.25 < sigma < 0.35, sigma  # the true 0.3
    assert new.info["ground_band"] == new.info["ground_noise_sigma"] * BuildingConfig().ground_noise_sigmas
