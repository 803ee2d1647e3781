"""The verified initial alignment on the issue's hard cases: a basement in the BIM, an undeclared up axis."""

from __future__ import annotations

import json

import numpy as np
from helpers.alignment_cases import site_case, write_run

from bim_align.align import sim3
from bim_align.align.config import InitConfig
from bim_align.align.initial import (
    initial_alignment,
    run_initial,
    verified_initial_alignment,
    verifier_from_evidence,
)
from bim_align.align.sampling import sample_surface
from bim_align.align.up_axis import asbuilt_up, infer_bim_up
from bim_align.align.verify import build_evidence

# Smaller than the presets so the tests stay a few seconds; the benchmark runs the real settings.
CFG = InitConfig(n_samples=5000, candidate_icp_samples=2000, yaw_peaks=1, refit_top=2)


def test_a_basement_wider_than_the_footprint_is_left_out_of_the_scale():
    c = site_case(2, basement=6.0)  # Y-up BIM, a 4 m deep basement 6 m wider than the building on every side
    A = c.building[np.random.default_rng(0).choice(len(c.building), CFG.n_samples, replace=False)]
    ev = build_evidence(c.cameras, c.building, CFG.verify, c.depth, ground_plane=c.ground)
    bim_up = infer_bim_up(c.vertices, c.faces, c.up_axis)
    sfm_up = asbuilt_up(np.array([cam.R for cam in c.cameras.values()]), c.ground)
    # The footprint search alone takes the scale from the whole BIM's extents, the basement's included.
    B = sample_surface(c.vertices, c.faces, CFG.n_samples, seed=0)[0]
    old = sim3.sim3_difference(initial_alignment(B, A, CFG, bim_up.hypotheses[0], sfm_up.up).T, c.T_true)
    assert old["scale_ratio"] < 0.8
    vi = verified_initial_alignment(
        c.vertices,
        c.faces,
        A,
        verifier_from_evidence(ev, c.vertices, c.faces, c.building, CFG),
        CFG,
        bim_up,
        sfm_up,
    )
    err = sim3.sim3_difference(vi.T, c.T_true)
    assert err["rotation_deg"] < 2.0 and abs(err["scale_ratio"] - 1.0) < 0.03, err
    best = vi.candidates[vi.best]
    assert best["refined"] == "visible_refit" and best["refit_from_start"]["rounds"][0]["visible"] < 0.7
    assert vi.margin > CFG.verify.min_margin


def test_run_initial_infers_an_undeclared_up_axis_and_writes_the_verified_choice(tmp_path):
    c = site_case(4)  # Z-up BIM whose geometry does not settle the sign: both signs are hypotheses
    a = write_run(c, tmp_path, units="mm")  # an OBJ with no up axis declared anywhere
    art = run_initial(a["bim"], a["building"], a["recon"], CFG, a["run"])
    doc = json.loads(a["run"].alignment_json.read_text())
    T = np.asarray(doc["bim_to_sfm"])
    err = sim3.sim3_difference(T, c.T_true)
    assert err["rotation_deg"] < 2.0 and abs(err["scale_ratio"] - 1.0) < 0.03, err
    np.testing.assert_allclose(np.asarray(doc["sfm_to_bim"]) @ T, np.eye(4), atol=1e-9)
    search = doc["init_search"]
    assert search["method"] == "verified"
    assert search["bim_up"]["axis"] == "z?" and search["bim_up"]["method"].startswith("geometry")
    assert len(search["bim_up"]["hypotheses"]) == 2
    up = search["asbuilt_up"]
    assert up["source"] == "ground_plane+cameras" and up["agree"] and up["angle_deg"] < 15.0
    kinds = {x["kind"] for x in doc["init_candidates"]}
    assert kinds == {"pca24", "up_yaw"} and sum(x["chosen"] for x in doc["init_candidates"]) == 1
    chosen = next(x for x in doc["init_candidates"] if x["chosen"])
    assert chosen["score"] == max(x["score"] for x in doc["init_candidates"])
    assert set(chosen["terms"]) >= {"support", "violation", "front", "silhouette", "footprint", "score"}
    assert doc["confidence"]["level"] == "high" and doc["confidence"]["stage"] == "init"
    assert doc["stages_confidence"]["init"]["margin"] > 0.1
    assert art.summary["stages_confidence"]["init"]["level"] == "high"


def test_floors_not_built_yet_are_neither_hidden_underground_nor_counted_against_the_truth():
    # The BIM holds the building twice over (the upper copy not built yet). Sunk by a storey height the
    # upper copy explains the photos exactly as well, with the built part hidden underground: the
    # ground breaks that tie. At the truth the unbuilt copy is looked through, not a violation.
    c = site_case(1, unbuilt=True)
    A = c.building[np.random.default_rng(0).choice(len(c.building), CFG.n_samples, replace=False)]
    ev = build_evidence(c.cameras, c.building, CFG.verify, c.depth, ground_plane=c.ground)
    verifier = verifier_from_evidence(ev, c.vertices, c.faces, c.building, CFG)
    truth = verifier(c.T_true)
    assert truth["violation"] < 0.15 and truth["above_built"] > 0.1 and truth["score"] > 1.0
    vi = verified_initial_alignment(
        c.vertices,
        c.faces,
        A,
        verifier,
        CFG,
        infer_bim_up(c.vertices, c.faces, c.up_axis),
        asbuilt_up(np.array([cam.R for cam in c.cameras.values()]), c.ground),
    )
    err = sim3.sim3_difference(vi.T, c.T_true)
    centre = c.vertices.mean(0)
    shift = np.linalg.norm(sim3.apply(vi.T, centre) - sim3.apply(c.T_true, centre))
    assert err["rotation_deg"] < 2.0 and abs(err["scale_ratio"] - 1.0) < 0.03, err
    assert shift < 0.03 * ev.scale, shift
    assert vi.candidates[vi.best]["terms"]["below_ground"] < 0.05


def _storeys(levels: list[float], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Samples and normals of a 10 x 10 m block: upward-facing slab tops at ``levels``, walls between."""
    B, N = [], []
    for z in levels:
        xy = rng.uniform(0, 10, (400, 2))
        B.append(np.c_[xy, np.full(400, z)])
        N.append(np.tile([0.0, 0.0, 1.0], (400, 1)))
    walls = np.c_[np.zeros(800), rng.uniform(0, 10, 800), rng.uniform(min(levels), max(levels), 800)]
    B.append(walls)
    N.append(np.tile([1.0, 0.0, 0.0], (800, 1)))
    return np.concatenate(B), np.concatenate(N)


def test_the_storey_height_is_the_spacing_of_the_bims_floor_levels_under_the_pose():
    from scipy.spatial.transform import Rotation

    from bim_align.align.initial import storey_height

    rng = np.random.default_rng(0)
    z = np.array([0.0, 0.0, 1.0])
    B, N = _storeys([-3.0, 0.0, 3.0, 6.0, 9.0], rng)  # a basement floor, the ground floor, three more
    R = Rotation.from_rotvec([0.3, -0.5, 0.9]).as_matrix()
    T = sim3.sim3_matrix(0.25, R, np.array([4.0, -2.0, 1.0]))
    assert abs(storey_height(B, N, T, R @ z) - 0.75) < 1e-6  # 3 m at 0.25 SfM units per metre
    # a steel frame: the beams' tops a slab's depth (0.4 m) below every slab; the storeys still repeat 3 m
    B2, N2 = _storeys([-0.4, 0.0, 2.6, 3.0, 5.6, 6.0, 8.6, 9.0], rng)
    assert abs(storey_height(B2, N2, np.eye(4), z) - 3.0) < 1e-6
    # a facade (no floor) and a single slab have no storeys
    wall = N[:, 0] == 1.0
    assert storey_height(B[wall], N[wall], np.eye(4), z) is None
    one = (N[:, 2] == 1.0) & (B[:, 2] == 0.0)
    assert storey_height(B[one], N[one], np.eye(4), z) is None


def test_the_storey_height_holds_under_a_pose_tilted_a_little_off_the_as_built_up():
    """Levels are found along the BIM's own level direction: along the as-built up, a 40 m steel frame whose
    pose is 0.7 deg off spread each slab's tops over 0.5 m, split the levels and gave a beam's depth (zoo 47)."""
    from scipy.spatial.transform import Rotation

    from bim_align.align.initial import storey_height

    B, N = _storeys([-0.4, 0.0, 2.6, 3.0, 5.6, 6.0, 8.6, 9.0], np.random.default_rng(2))
    B[:, :2] *= 4.0  # a 40 x 40 m frame
    tilt = Rotation.from_rotvec(np.radians(0.7) * np.array([1.0, 0.0, 0.0])).as_matrix()
    T = sim3.sim3_matrix(0.1, tilt, np.zeros(3))
    assert abs(storey_height(B, N, T, np.array([0.0, 0.0, 1.0])) - 0.3) < 1e-6  # 3 m at 0.1 units per metre


def test_a_candidate_a_storey_off_is_moved_onto_the_storey_that_verifies_better():
    from types import SimpleNamespace

    from bim_align.align.initial import _add_storey_shifts

    B, N = _storeys([0.0, 3.0, 6.0, 9.0], np.random.default_rng(1))
    up = np.array([0.0, 0.0, 1.0])
    truth = np.eye(4)
    low = sim3.sim3_matrix(1.0, np.eye(3), -3.0 * up)  # the ICP's basin a storey low

    class Verifier:
        def __init__(self, T_best):
            self.T_best, self.evidence = T_best, SimpleNamespace(ground=np.r_[up, 0.0])

        def __call__(self, T):
            return {"score": 1.0 - float(np.linalg.norm(np.asarray(T)[:3, 3] - self.T_best[:3, 3]))}

    cands = [{"T": low, "score": Verifier(truth)(low)["score"], "terms": {}, "refined": "visible_refit"}]
    fit = SimpleNamespace(B=B, N=N, verifier=Verifier(truth), cfg=InitConfig())
    _add_storey_shifts(cands, [0], fit)
    assert [c["refined"] for c in cands] == ["visible_refit", "a storey up"]
    np.testing.assert_allclose(cands[1]["T"], truth, atol=1e-9)
    assert cands[1]["storey_shifted_from"] == 0 and cands[1]["score"] > cands[0]["score"]
    # at the right storey already: neither shift verifies better, nothing is added
    cands = [{"T": truth, "score": 1.0, "terms": {}, "refined": "visible_refit"}]
    _add_storey_shifts(cands, [0], fit)
    assert len(cands) == 1
