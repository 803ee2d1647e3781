"""The progress stage's pieces on their own: offset fit, sampling, the status rule, visibility and
free space, LAS precision far from the origin."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from bim_align.align import sim3
from bim_align.artifacts import AlignmentArtifact
from bim_align.cameras import Camera
from bim_align.geometry import look_at
from bim_align.progress.bim_frame import read_las, write_las
from bim_align.progress.config import ProgressConfig
from bim_align.progress.evidence import fit_offset
from bim_align.progress.frames import sfm_to_bim
from bim_align.progress.status import classify
from bim_align.progress.visibility import ElementRaycaster, observe, sample_elements
from bim_align.synthetic.building import box_mesh
from bim_align.synthetic.trajectory import intrinsics


def _box_points(t: np.ndarray, noise: float, seed: int = 0, faces: tuple[int, ...] = tuple(range(6))):
    """Signed distances and normals of points on a unit box's faces displaced by ``t``."""
    rng = np.random.default_rng(seed)
    normals = np.array([[-1, 0, 0], [1, 0, 0], [0, -1, 0], [0, 1, 0], [0, 0, -1], [0, 0, 1.0]])[list(faces)]
    n = np.repeat(normals, 200, axis=0)
    return n @ t + rng.normal(0, noise, len(n)), n


def test_fit_offset_recovers_a_displacement_and_ignores_outliers() -> None:
    t = np.array([0.05, -0.02, 0.01])
    signed, n = _box_points(t, 0.005)
    signed[:40] += 0.5  # stray points of a neighbour
    est, keep = fit_offset(signed, n, 0.05, floor=0.001)
    assert np.allclose(est, t, atol=0.002)
    assert not keep[:40].any() and keep[40:].mean() > 0.95


def test_fit_offset_leaves_unobservable_directions_at_zero() -> None:
    # A wall seen on its two faces along x only: y and z are not constrained by the points.
    signed, n = _box_points(np.array([0.04, 0.3, -0.2]), 0.002, faces=(0, 1))
    est, _ = fit_offset(signed, n, 0.05, floor=0.001)
    assert est[0] == pytest.approx(0.04, abs=0.002)
    assert est[1] == 0.0 and est[2] == 0.0


def test_sample_elements_area_weighted_with_a_floor() -> None:
    v1, f1 = box_mesh(np.zeros(3), np.array([10.0, 10.0, 1.0]))
    v2, f2 = box_mesh(np.array([20.0, 0, 0]), np.array([20.1, 0.1, 0.1]))
    V, F = np.vstack([v1, v2]), np.vstack([f1, f2 + 8])
    fe = np.repeat([0, 1], 12)
    s = sample_elements(V, F, fe, 2, 5000, 50, seed=3)
    counts = np.bincount(s.element)
    assert counts[1] == 50 and counts[0] == pytest.approx(5000, rel=0.01)
    assert np.all(fe[s.face] == s.element)
    # Every sample lies on its face's plane.
    tri = V[F[s.face]]
    assert np.abs(np.einsum("ij,ij->i", s.points - tri[:, 0], s.normals)).max() < 1e-9
    # Area weighting inside an element: the two 10x10 faces hold 200/240 of the big box's area.
    big = s.element == 0
    assert np.mean(np.abs(s.normals[big, 2]) > 0.5) == pytest.approx(200 / 240, abs=0.03)


@pytest.mark.parametrize(
    "args, expected",
    [
        ((0.0, 0, 0.0, None, None, 0), "not_visible"),
        ((0.6, 100, 0.9, None, 0.5, 100), "built"),
        ((0.6, 100, 0.9, None, 5.0, 100), "deviating"),
        ((0.6, 100, 0.9, None, 5.0, 10), "built"),  # too few points to call it deviating
        ((0.6, 100, 0.3, None, None, 0), "partial"),
        ((0.6, 100, 0.05, None, None, 0), "not_built"),
        ((0.6, 100, 0.05, 0.05, None, 0), "not_visible"),  # a hole of the dense cloud: no verdict
        ((0.6, 100, 0.05, 0.8, None, 0), "not_built"),  # seen through: free space
        ((0.6, 100, 0.3, 0.1, None, 0), "built"),  # 0.3 of 0.4 observed is supported
    ],
)
def test_status_rule(args: tuple, expected: str) -> None:
    vis, n_vis, sup, free, offset, n_points = args
    assert classify(vis, n_vis, sup, free, offset, n_points, 3.0, ProgressConfig()) == expected


def test_config_is_bounded_and_ordered() -> None:
    with pytest.raises(ValidationError):
        ProgressConfig(n_samples=10)
    with pytest.raises(ValidationError):
        ProgressConfig(built_fraction=0.2, not_built_fraction=0.3)
    with pytest.raises(ValidationError):
        ProgressConfig(unknown_field=1)


def test_sfm_to_bim_inverts_the_final_alignment() -> None:
    T = sim3.sim3_matrix(
        0.004, sim3.perturbation(30.0, 0.0, 0.0, np.zeros(3))[:3, :3], np.array([3.0, -2, 1])
    )
    M = sfm_to_bim(AlignmentArtifact(run_dir="/tmp", bim_to_sfm=T.tolist()))
    X = np.array([[1000.0, 2000.0, 300.0]])
    assert np.allclose(sim3.apply(M, sim3.apply(T, X)), X, atol=1e-9)


def test_observe_top_face_seen_bottom_hidden_and_free_space() -> None:
    V, F = box_mesh(np.zeros(3), np.array([2.0, 2.0, 1.0]))
    fe = np.zeros(len(F), dtype=np.int64)
    s = sample_elements(V, F, fe, 1, 4000, 10, seed=1)
    K = intrinsics(200, 200, 60.0)
    cam = Camera("a.jpg", K, look_at(np.array([1.0, 1.001, 8.0]), np.array([1.0, 1.0, 0.0])), 200, 200)
    caster = ElementRaycaster(V, F)
    top, bottom = s.normals[:, 2] > 0.5, s.normals[:, 2] < -0.5
    obs = observe(s, [cam], caster, fe, 80.0, 0.002)
    assert obs.views[top].min() == 1 and obs.views[bottom].max() == 0
    # A depth map of the ground 1 unit below the box's base: the camera sees past the box.
    depth = np.full((200, 200), 9.0, dtype=np.float32)
    obs = observe(s, [cam], caster, fe, 80.0, 0.002, depth=lambda name: depth, depth_tolerance=0.1)
    assert obs.beyond[top].min() == 1 and obs.agree.max() == 0
    depth[:] = 7.0  # the top face where the BIM has it
    obs = observe(s, [cam], caster, fe, 80.0, 0.002, depth=lambda name: depth, depth_tolerance=0.1)
    assert obs.agree[top].min() == 1 and obs.beyond.max() == 0


def test_las_keeps_millimetres_far_from_the_origin(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    P = np.array([612345.6789, -345678.1234, 12.5]) + rng.uniform(-30000, 30000, (500, 3))
    cls = rng.integers(1, 7, 500).astype(np.uint8)
    write_las(tmp_path / "a.laz", P, rng.integers(0, 256, (500, 3)), cls, resolution=1.0)
    Q, c = read_las(tmp_path / "a.laz")
    assert np.abs(Q - P).max() <= 0.5 + 1e-6
    assert np.array_equal(c, cls)


def test_mesh_elements_take_sidecar_classes_or_node_names(tmp_path: Path) -> None:
    import json

    from bim_align.io.bim import load_bim
    from bim_align.io.config import BimConfig
    from bim_align.progress.elements import element_infos
    from bim_align.run_folder import RunFolder

    v, f = box_mesh(np.zeros(3), np.ones(3))
    lines = [f"v {x} {y} {z}" for x, y, z in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    obj = tmp_path / "a" / "bim.obj"
    obj.parent.mkdir()
    obj.write_text("\n".join(lines) + "\n")
    plain = element_infos(load_bim([str(obj)], BimConfig(units="m"), RunFolder(tmp_path / "run1")))
    assert (
        len(plain) == 1 and plain[0].ifc_class is None and plain[0].name == plain[0].id
    )  # one ungrouped mesh
    (obj.parent / "bim_elements.json").write_text(
        json.dumps({"face_element": ["E1"] * 6 + ["E2"] * 6, "elements": {"E1": "IfcWall", "E2": "IfcSlab"}})
    )
    side = element_infos(load_bim([str(obj)], BimConfig(units="m"), RunFolder(tmp_path / "run2")))
    assert [(e.id, e.ifc_class, e.name, e.storey) for e in side] == [
        ("E1", "IfcWall", None, None),
        ("E2", "IfcSlab", None, None),
    ]
