"""UAV-like survey poses: an oblique orbit plus oblique straight passes, all looking at the building.

Neighbouring views stay within about 15 degrees (FIELD-NOTES: 30 degrees apart registered 3 of
12); the orbit radius is set from the building's size and the field of view so the building fills
most of the frame.
"""

from __future__ import annotations

import numpy as np

from bim_align.geometry import look_at


def intrinsics(width: int, height: int, hfov_deg: float) -> np.ndarray:
    f = 0.5 * width / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[f, 0, width / 2.0], [0, f, height / 2.0], [0, 0, 1.0]])


def survey_poses(
    rng: np.random.Generator,
    n_images: int,
    centre: np.ndarray,
    radius_m: float,
    vfov_deg: float,
    orbit_fraction: float,
    elevation_deg: float,
    pass_elevation_step_deg: float,
) -> list[np.ndarray]:
    """cam_from_world matrices: an orbit of ``orbit_fraction`` of the images, the rest on passes.

    ``radius_m`` is the building's bounding-sphere radius; the camera distance fits it in the
    vertical field of view with a margin.
    """
    dist = radius_m / np.tan(np.radians(vfov_deg) / 2) / 0.9
    n_orbit = max(3, round(n_images * orbit_fraction))
    n_pass = n_images - n_orbit
    poses = []
    phase = rng.uniform(0, 2 * np.pi)
    el = np.radians(elevation_deg)
    for k in range(n_orbit):
        az = phase + 2 * np.pi * k / n_orbit
        e = el + np.radians(rng.uniform(-1, 1))
        d = dist * rng.uniform(0.95, 1.05)
        C = centre + d * np.array([np.cos(az) * np.cos(e), np.sin(az) * np.cos(e), np.sin(e)])
        target = centre + rng.normal(0, 0.015 * radius_m, 3)
        poses.append(look_at(C, target))
    # Passes: straight lines at a steeper elevation, crossing azimuths the orbit already covers;
    # each pass spans an azimuth range with the orbit's spacing so it links into the orbit.
    n_lines = 1 if n_pass <= 6 else 2
    per_line = [n_pass // n_lines + (1 if i < n_pass % n_lines else 0) for i in range(n_lines)]
    step = 2 * np.pi / n_orbit
    for li, m in enumerate(per_line):
        if m == 0:
            continue
        e = el + np.radians(pass_elevation_step_deg)
        az0 = phase + np.pi * li + rng.uniform(0, step)
        span = step * (m - 1)
        # Points along the chord between the azimuth ends, at the pass elevation's distance.
        a_ends = [az0 - span / 2, az0 + span / 2]
        ends = [
            centre + dist * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
            for a in a_ends
        ]
        for k in range(m):
            s = 0.5 if m == 1 else k / (m - 1)
            C = (1 - s) * ends[0] + s * ends[1]
            target = centre + rng.normal(0, 0.015 * radius_m, 3)
            poses.append(look_at(C, target))
    return poses


def neighbour_angles_deg(poses: list[np.ndarray]) -> np.ndarray:
    """For each view, the smallest angle between its optical axis and any other view's."""
    z = np.stack([p[2, :3] for p in poses])
    c = np.clip(z @ z.T, -1, 1)
    np.fill_diagonal(c, -1)
    return np.degrees(np.arccos(c.max(axis=1)))


def view_graph_components(poses: list[np.ndarray], max_angle_deg: float) -> int:
    """Connected components of the graph linking views whose optical axes differ by < max_angle_deg."""
    z = np.stack([p[2, :3] for p in poses])
    adj = np.degrees(np.arccos(np.clip(z @ z.T, -1, 1))) < max_angle_deg
    seen = np.zeros(len(poses), dtype=bool)
    comps = 0
    for s in range(len(poses)):
        if seen[s]:
            continue
        comps += 1
        stack = [s]
        seen[s] = True
        while stack:
            i = stack.pop()
            for j in np.flatnonzero(adj[i] & ~seen):
                seen[j] = True
                stack.append(int(j))
    return comps


def arc_poses(
    rng: np.random.Generator,
    n_images: int,
    centre: np.ndarray,
    radius_m: float,
    vfov_deg: float,
    facing_az: float,
    span_deg: float,
    elevations_deg: tuple[float, ...],
) -> list[np.ndarray]:
    """cam_from_world matrices on arcs in front of one facade (a facade survey, not an orbit).

    ``facing_az`` is the facade's outward direction (radians about z); the views spread over
    ``span_deg`` of azimuth around it, one arc per elevation, the images shared out between arcs.
    """
    dist = radius_m / np.tan(np.radians(vfov_deg) / 2) / 0.9
    rows = len(elevations_deg)
    per_row = [n_images // rows + (1 if i < n_images % rows else 0) for i in range(rows)]
    poses = []
    for el_deg, m in zip(elevations_deg, per_row):
        e = np.radians(el_deg)
        for k in range(m):
            s = 0.5 if m == 1 else k / (m - 1)
            az = facing_az + np.radians(span_deg) * (s - 0.5) + np.radians(rng.uniform(-0.5, 0.5))
            d = dist * rng.uniform(0.97, 1.03)
            C = centre + d * np.array([np.cos(az) * np.cos(e), np.sin(az) * np.cos(e), np.sin(e)])
            poses.append(look_at(C, centre + rng.normal(0, 0.015 * radius_m, 3)))
    return poses
