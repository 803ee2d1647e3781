"""Up directions: the BIM's inferred from its geometry when undeclared, the as-built's from ground and cameras."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from bim_align.align.up_axis import asbuilt_up, infer_bim_up
from bim_align.geometry import look_at
from bim_align.synthetic.site import make_site

# world z-up -> another BIM up: x_b = M x_w
TO_AXIS = {
    "z": np.eye(3),
    "y": np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]),
    "-y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
    "x": np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]]),
}


def generator_building(seed: int, axis: str) -> tuple[np.ndarray, np.ndarray]:
    """The generator's building (metres, z-up), re-exported with ``axis`` up and in millimetres."""
    bv, bf, _ = make_site(seed).building.mesh()
    return 1000.0 * bv @ TO_AXIS[axis].T + 5e5, bf


@pytest.mark.parametrize("axis", ["z", "y", "-y", "x"])
def test_up_axis_inferred_from_the_geometry_of_generator_buildings(axis):
    settled = 0
    for seed in range(6):
        V, F = generator_building(seed, axis)
        up = infer_bim_up(V, F)
        assert up.method.startswith("geometry"), up.method
        assert up.axis.rstrip("?").lstrip("-") == axis.lstrip("-"), (seed, up.axis)
        true = TO_AXIS[axis] @ np.array([0.0, 0.0, 1.0])
        if up.sign_settled:
            settled += 1
            assert len(up.hypotheses) == 1 and np.allclose(up.hypotheses[0], true), (
                seed,
                up.axis,
                up.evidence,
            )
        else:  # both signs stay hypotheses: the verification decides
            assert any(np.allclose(h, true) for h in up.hypotheses)
            assert any(np.allclose(h, -true) for h in up.hypotheses)
    assert settled >= 4  # the generator's buildings are bottom-heavy (unfinished top storey, core)


def test_a_closed_symmetric_box_keeps_both_signs_and_a_declared_axis_wins():
    box = trimesh.creation.box(extents=[30.0, 12.0, 6.0])
    V = box.vertices @ TO_AXIS["y"].T
    up = infer_bim_up(V, box.faces)
    assert up.axis == "y?" and not up.sign_settled
    assert {tuple(h) for h in up.hypotheses} == {(0.0, 1.0, 0.0), (0.0, -1.0, 0.0)}
    # Roof 30 x 12 against a long wall 30 x 9: no clear winner, both axes (and both signs) stay.
    tall = trimesh.creation.box(extents=[30.0, 12.0, 9.0])
    up = infer_bim_up(tall.vertices @ TO_AXIS["y"].T, tall.faces)
    assert up.axis == "y?" and len(up.hypotheses) == 4
    assert {tuple(h) for h in up.hypotheses[2:]} == {(0.0, 0.0, 1.0), (0.0, 0.0, -1.0)}
    declared = infer_bim_up(V, box.faces, "z", "IFC")
    assert declared.axis == "z" and declared.sign_settled and declared.method == "declared (IFC)"
    assert np.allclose(declared.hypotheses, [[0.0, 0.0, 1.0]])


def test_a_facade_is_not_taken_for_a_floor_and_an_open_roof_settles_the_sign():
    # A facade-only BIM is thin along its normal (y): its large face area is not a floor. Window
    # recesses give horizontal sills and lintels (z) and vertical jambs (x); the sills win.
    parts = [
        trimesh.creation.box(
            extents=[20.0, 0.3, 12.0], transform=trimesh.transformations.translation_matrix([0, 0, 6])
        )
    ]
    for x in (-6.0, 0.0, 6.0):
        for z in (2.0, 6.0, 10.0):
            parts.append(
                trimesh.creation.box(
                    extents=[3.0, 0.6, 1.2],
                    transform=trimesh.transformations.translation_matrix([x, -0.3, z]),
                )
            )
    facade = trimesh.util.concatenate(parts)
    up = infer_bim_up(facade.vertices, facade.faces)
    assert "y" in up.evidence["thin_axes"]
    assert up.axis.rstrip("?") in ("z", "-z")
    # An open shell (walls and a roof, no underside), as a photogrammetric or facade BIM often is: more
    # area faces up than down, which settles the sign.
    shell = trimesh.creation.box(extents=[24.0, 16.0, 4.0])
    keep = shell.face_normals[:, 2] > -0.5
    open_shell = trimesh.Trimesh(shell.vertices @ TO_AXIS["-y"].T, shell.faces[keep])
    up = infer_bim_up(open_shell.vertices, open_shell.faces)
    assert up.sign_settled and up.axis == "-y", up.evidence


def _cameras_looking_at_origin(n: int, up: np.ndarray, elevation_deg: float) -> np.ndarray:
    """Rotations (world -> camera) of an orbit about ``up`` looking at the origin, horizon level."""
    z_up = up / np.linalg.norm(up)
    a = np.cross(z_up, [1.0, 0, 0] if abs(z_up[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(z_up, a)
    Rs = []
    for phi in np.linspace(0, 2 * np.pi, n, endpoint=False):
        el = np.radians(elevation_deg)
        c = np.cos(el) * (np.cos(phi) * a + np.sin(phi) * b) + np.sin(el) * z_up
        Rs.append(look_at(c, np.zeros(3), up=z_up)[:3, :3])
    return np.array(Rs)


def test_asbuilt_up_from_ground_and_cameras_must_agree():
    rng = np.random.default_rng(0)
    up = rng.normal(size=3)
    up /= np.linalg.norm(up)
    R = _cameras_looking_at_origin(12, up, 40.0)
    ok = asbuilt_up(R, [*up, 1.5])
    assert ok.source == "ground_plane+cameras" and ok.agree and ok.trusted
    assert ok.angle_deg < 1.0 and np.allclose(ok.up, up) and np.allclose(ok.cameras, up, atol=1e-6)
    # A "ground" 30 degrees off the cameras' gravity (a facade or a slope taken for the ground): recorded, not trusted.
    tilt = np.cross(up, [1.0, 0, 0])
    tilt /= np.linalg.norm(tilt)
    off = np.cos(np.radians(30)) * up + np.sin(np.radians(30)) * tilt
    bad = asbuilt_up(R, [*off, 0.0])
    assert bad.agree is False and not bad.trusted and bad.angle_deg == pytest.approx(30.0, abs=0.5)
    # Nadir photos carry no gravity in their image axes: the ground alone decides.
    nadir = _cameras_looking_at_origin(8, up, 90.0)
    only_ground = asbuilt_up(nadir, [*up, 0.0])
    assert only_ground.source == "ground_plane" and only_ground.camera_consistency < 0.5
    assert asbuilt_up(R, None).source == "cameras"
    assert asbuilt_up(np.zeros((0, 3, 3)), None).up is None


def test_cameras_on_an_arc_in_front_of_a_facade_give_gravity_despite_their_pitch():
    # A facade survey: an arc of 100 degrees, pitched 30 degrees down. The mean image-up leans towards the
    # facade by about the pitch; the image-right axes stay horizontal and give the vertical exactly.
    up = np.array([0.0, 0.0, 1.0])
    R = _cameras_looking_at_origin(24, up, 30.0)[:7]  # 7 of 24 orbit positions: a 105-degree arc
    lean = -R[:, 1, :].mean(0)
    lean /= np.linalg.norm(lean)
    assert np.degrees(np.arccos(lean @ up)) > 10.0
    est = asbuilt_up(R, [*up, 0.0])
    assert est.agree and est.angle_deg < 0.5 and np.allclose(est.cameras, up, atol=1e-6)
    # all cameras facing one way: the image-right axes fix nothing, the mean image-up is the fallback
    same = np.repeat(R[:1], 5, axis=0)
    assert asbuilt_up(same, None).source == "cameras"
