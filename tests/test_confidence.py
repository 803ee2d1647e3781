"""Confidence of each stage, stages that never hand on a worse pose, multi-start, and alignment.json."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers.alignment_cases import site_case, turned, write_run

import bim_align.align.refine as refine_mod
from bim_align.align import sim3
from bim_align.align.alignment_file import confidence_of, read_alignment, stage_matrices, write_alignment
from bim_align.align.confidence import assess, up_cosine
from bim_align.align.config import InitConfig, TrainConfig
from bim_align.align.initial import run_initial, verifier_from_evidence
from bim_align.align.trainer import TrainResult
from bim_align.align.verify import build_evidence
from bim_align.artifacts import AlignmentArtifact

CFG = InitConfig(n_samples=5000, candidate_icp_samples=2000, yaw_peaks=1, refit_top=2)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_deliberately_wrong_start_is_low_and_the_truth_is_high(seed):
    c = site_case(seed)
    ev = build_evidence(c.cameras, c.building, CFG.verify, c.depth, ground_plane=c.ground)
    verify = verifier_from_evidence(ev, c.vertices, c.faces, c.building, CFG)
    up, ctr = c.ground[:3], c.building.mean(0)
    side = np.cross(up, [0.3, 1.0, 0.2])
    side /= np.linalg.norm(side)
    search = {
        "bim_up": {
            "sign_settled": True,
            "hypotheses": [[0.0, 0.0, 1.0] if c.up_axis == "z" else [0.0, 1.0, 0.0]],
        },
        "asbuilt_up": {"up": up.tolist()},
    }

    def level(T):
        return assess(verify(T), CFG.verify, None, up_cosine(T, search))

    assert level(c.T_true)["level"] == "high", level(c.T_true)
    for name, T in {
        "turned 20 deg about the vertical": turned(c.T_true, 20, up, ctr),
        "tilted 20 deg": turned(c.T_true, 20, side, ctr),
        "turned 180 deg (front and back swapped)": turned(c.T_true, 180, up, ctr),
        "flipped upside down": turned(c.T_true, 180, side, ctr),
    }.items():
        conf = level(T)
        assert conf["level"] == "low", (name, conf)
        assert conf["reasons"] and all(isinstance(r, str) for r in conf["reasons"])
    assert any("up axis" in r for r in level(turned(c.T_true, 180, side, ctr))["reasons"])


@pytest.fixture(scope="module")
def stage_run(tmp_path_factory):
    """A run folder after a verified initial stage (site 1: Z-up, mm, declared)."""
    c = site_case(1)
    a = write_run(c, tmp_path_factory.mktemp("confidence"), units="mm", up_axis="z")
    a["init"] = run_initial(a["bim"], a["building"], a["recon"], CFG, a["run"])
    a["case"] = c
    return a


def _fake_refine(result_of, faces_seen=None):
    """A stand-in for the 3DGS phase: ``result_of(start) -> matrix`` (records its starts); ``faces_seen(n)``,
    when given, decides the result from the number of faces it was given instead."""
    calls = []

    def fake(V, F, previous, views, cfg, **kwargs):
        calls.append(np.asarray(previous))
        T = np.asarray(
            result_of(np.asarray(previous)) if faces_seen is None else faces_seen(len(F)), np.float64
        )
        return refine_mod.StageOutcome(T, TrainResult(delta=T @ sim3.invert_sim3(previous)), [])

    return fake, calls


def _coarse(a, alignment, monkeypatch, result_of, faces_seen=None, **cfg):
    fake, calls = _fake_refine(result_of, faces_seen)
    monkeypatch.setattr(refine_mod, "refine_alignment", fake)
    art = refine_mod.run_coarse(
        a["survey"], a["recon"], a["bim"], alignment, a["priors"], TrainConfig(mask="none", **cfg), a["run"]
    )
    return art, calls


def test_the_initial_stage_is_confident_at_a_correct_start(stage_run):
    c, init = stage_run["case"], stage_run["init"]
    assert sim3.rotation_angle_deg(np.asarray(init.bim_to_sfm), c.T_true) < 2.0
    conf = init.summary["stages_confidence"]["init"]
    assert conf["level"] == "high" and conf["margin"] > CFG.verify.min_margin
    # the margin's comparison view by view is recorded with it: the chosen pose wins every view
    views = conf["margin_views"]
    assert views == init.init_search["margin_views"] and conf["margin_source"] == "init"
    assert views["wins"] == views["views"] > 1 and views["t"] > 3.0


def test_a_small_margin_counts_when_every_view_agrees_on_it():
    cfg = InitConfig().verify
    terms = {"score": 1.0, "support": 0.5, "violation": 0.02}
    consistent = {"views": 12, "wins": 12, "mean": 0.01, "t": 6.0}
    coin_toss = {"views": 12, "wins": 7, "mean": 0.01, "t": 0.8}
    conf = assess(terms, cfg, 0.01, margin_views=consistent)
    assert conf["level"] == "high" and "margin" not in conf["fired"]
    assert "consistent over the views" in conf["reasons"][0] and conf["margin_views"] == consistent
    conf = assess(terms, cfg, 0.01, margin_views=coin_toss)
    assert conf["level"] == "low" and conf["fired"] == ["margin"] and "7 of 12 views" in conf["reasons"][0]
    assert assess(terms, cfg, 0.01)["fired"] == ["margin"]  # nothing measured view by view
    # a rival that scores higher stays a reason, however the views split; the rule can be switched off
    assert assess(terms, cfg, -0.01, margin_views={**consistent, "t": -6.0})["fired"] == ["margin"]
    off = cfg.model_copy(update={"min_margin_t": None})
    assert assess(terms, off, 0.01, margin_views=consistent)["fired"] == ["margin"]
    # the photos' edges fitted a tied rival better: the views' consistency does not stand against that
    conf = assess(terms, cfg, 0.01, margin_views=consistent, edges_prefer_rival=True)
    assert conf["fired"] == ["margin"] and "edges fit a tied rival better" in conf["reasons"][0]
    assert assess(terms, cfg, 0.05)["level"] == "high"


def test_edges_prefer_rival_reads_the_edge_tie_break_record():
    from bim_align.align.confidence import edges_prefer_rival

    def tie(chosen, costs):
        return {
            "chosen": chosen,
            "candidates": [{"candidate": k, "cost": v, "finite": True} for k, v in costs],
        }

    assert not edges_prefer_rival(None) and not edges_prefer_rival({})
    assert not edges_prefer_rival(tie(3, [(3, 0.0351), (7, 0.0366)]))
    assert edges_prefer_rival(tie(3, [(3, 0.0382), (7, 0.0381)]))  # by however little
    assert not edges_prefer_rival(tie(3, [(3, 0.0382)]))  # nothing to compare
    unfinished = tie(3, [(3, 0.0382), (7, 0.01)])
    unfinished["candidates"][1]["finite"] = False
    assert not edges_prefer_rival(unfinished)


def test_a_refinement_inherits_the_fair_margins_not_an_earlier_refinements_own(stage_run):
    """The initial margin and a multi-start's (poses refined alike) bound a later stage's; a coarse result
    that verified a little worse than its start does not make the fine result ambiguous."""
    from bim_align.align.confidence import _chained_margin

    art = stage_run["init"].model_copy(deep=True)
    views = {"views": 12, "wins": 12, "mean": 0.02, "t": 5.0}

    def chained(coarse, own=0.1, verification=None):
        art.summary["stages_confidence"] = {
            "init": {"margin": 0.2, "margin_source": "init"},
            "coarse": coarse,
        }
        return _chained_margin(own, None, art, verification or {})

    assert chained({"margin": 0.01, "margin_source": "own"}) == (0.1, None, "own")
    assert chained({"margin": 0.01, "margin_source": "multi-start", "margin_views": views}) == (
        0.01,
        views,
        "multi-start",
    )
    assert chained({"margin": 0.01})[0] == 0.01  # a record from before the source was kept: inherited
    assert chained({"margin": 0.5, "margin_source": "own"}, own=0.3) == (0.2, None, "init")
    fresh = {"multi_start_margin": 0.02, "multi_start_views": views}
    assert chained({"margin": 0.5, "margin_source": "own"}, verification=fresh) == (
        0.02,
        views,
        "multi-start",
    )


def test_a_stage_that_makes_things_worse_hands_on_its_start(stage_run, monkeypatch):
    c, init = stage_run["case"], stage_run["init"]
    T0 = np.asarray(init.bim_to_sfm)
    worse = turned(T0, 10.0, c.ground[:3], c.building.mean(0))
    art, calls = _coarse(stage_run, init, monkeypatch, lambda start: worse)
    assert len(calls) == 1
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), T0)
    np.testing.assert_allclose(np.asarray(art.bim_to_sfm), T0)
    ver = art.history["coarse"]["verification"]
    assert ver["outcome"].startswith("handed on its start") and ver["result_score"] < ver["start_score"]
    np.testing.assert_allclose(np.asarray(ver["rejected_matrix"]), worse)
    assert art.summary["coarse"]["verification"].startswith("handed on its start")
    doc = read_alignment(stage_run["run"])
    np.testing.assert_allclose(stage_matrices(doc)["coarse"], T0)
    conf = confidence_of(doc)
    assert conf["stage"] == "coarse" and conf["level"] == "high"  # the start it handed on is right
    assert any("discarded" in r for r in conf["reasons"])
    # switched off, the worse result goes through (and is reported low)
    art, _ = _coarse(stage_run, init, monkeypatch, lambda start: worse, keep_if_not_worse=False)
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), worse)


def test_a_stage_that_makes_things_worse_is_refined_again_without_the_elements_read_not_built(
    stage_run, monkeypatch
):
    """Unbuilt storeys pull a phase off the built ones (scale, sideways) without sinking it: a result that verifies
    worse than its start gets one more try without the elements read not built, kept only when it verifies."""
    c, init = stage_run["case"], stage_run["init"]
    T0 = np.asarray(init.bim_to_sfm)
    worse = turned(T0, 10.0, c.ground[:3], c.building.mean(0))
    better = turned(T0, 0.2, c.ground[:3], c.building.mean(0))
    F_all = refine_mod.stage_mesh(stage_run["bim"])[1]
    monkeypatch.setattr(
        refine_mod, "_built_faces", lambda run, bim, F, T: (F[: len(F) // 2], "left out half of the BIM")
    )
    art, calls = _coarse(
        stage_run, init, monkeypatch, None, faces_seen=lambda n: better if n < len(F_all) else worse
    )
    assert len(calls) == 2
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), better)
    tries = art.history["coarse"]["verification"]["tries"]
    assert tries[0]["handed_on_its_start"] and tries[0]["why"] == "verified worse than that start"
    assert tries[1]["retry"] and not tries[1]["handed_on_its_start"]
    assert any("verified worse than its start; refined again" in n for n in art.summary["coarse"]["notes"])
    # a retry that verifies worse too is handed on as well: the start goes on
    art, calls = _coarse(stage_run, init, monkeypatch, lambda start: worse)
    assert len(calls) == 2
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), T0)
    # switched off: one try, the start handed on
    art, calls = _coarse(
        stage_run,
        init,
        monkeypatch,
        None,
        faces_seen=lambda n: better if n < len(F_all) else worse,
        retry_worse_without_not_built=False,
    )
    assert len(calls) == 1
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), T0)


def test_a_stage_that_sinks_the_building_into_the_ground_hands_on_its_start(stage_run, monkeypatch):
    """Repeating storeys explain the photos as well a storey lower, the unbuilt floors hidden underground, and
    the depth verification may even score that higher: a result that puts clearly more of the BIM below the
    as-built ground than its start is discarded however it verifies; a small settling is kept."""
    c, init = stage_run["case"], stage_run["init"]
    T0 = np.asarray(init.bim_to_sfm)
    up = c.ground[:3] / np.linalg.norm(c.ground[:3])
    h = c.building @ up
    height = float(np.percentile(h, 99) - np.percentile(h, 1))

    def lowered(frac):
        return sim3.sim3_matrix(1.0, np.eye(3), -frac * height * up) @ T0

    real = refine_mod.stage_verifier

    def blind_to_the_ground(*a, **kw):
        v = real(*a, **kw)
        inner = v.__call__

        class Blind(type(v)):
            def __call__(self, T):  # every pose explains the photos equally well
                return {**inner(T), "score": 1.0}

        return Blind(v.evidence, v.bim, v.cfg, v.footprint)

    monkeypatch.setattr(refine_mod, "stage_verifier", blind_to_the_ground)
    sunk = lowered(0.4)
    art, _ = _coarse(stage_run, init, monkeypatch, lambda start: sunk)
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), T0)
    ver = art.history["coarse"]["verification"]
    assert ver["outcome"].startswith("handed on its start") and "below the as-built ground" in ver["outcome"]
    np.testing.assert_allclose(np.asarray(ver["rejected_matrix"]), sunk)
    # settling by 1 % of the height is no sinking
    settled = lowered(0.01)
    art, _ = _coarse(stage_run, init, monkeypatch, lambda start: settled)
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), settled)
    assert art.history["coarse"]["verification"]["outcome"] == "kept its result"
    # the sunk start refined again without the elements read not built there: that result is kept
    F_all = refine_mod.stage_mesh(stage_run["bim"])[1]
    monkeypatch.setattr(
        refine_mod, "_built_faces", lambda run, bim, F, T: (F[: len(F) // 2], "left out half of the BIM")
    )
    art, calls = _coarse(
        stage_run,
        init,
        monkeypatch,
        lambda start: sunk,
        faces_seen=lambda n: settled if n < len(F_all) else sunk,
    )
    assert len(calls) == 2
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), settled)
    tries = art.history["coarse"]["verification"]["tries"]
    assert tries[0]["handed_on_its_start"] and "below the as-built ground" in tries[0]["why"]
    assert tries[1]["retry"] and not tries[1]["handed_on_its_start"]
    assert any("left out half of the BIM" in n for n in art.summary["coarse"]["notes"])


def test_a_stage_that_improves_keeps_its_result_and_a_wrong_result_is_low(stage_run, monkeypatch):
    c, init = stage_run["case"], stage_run["init"]
    off = turned(c.T_true, 20.0, c.ground[:3], c.building.mean(0))
    start = init.model_copy(update={"bim_to_sfm": off.tolist(), "stages": {"init": off.tolist()}})
    art, _ = _coarse(stage_run, start, monkeypatch, lambda s: c.T_true)
    np.testing.assert_allclose(np.asarray(art.stages["coarse"]), c.T_true)
    assert art.history["coarse"]["verification"]["outcome"] == "kept its result"
    assert art.summary["stages_confidence"]["coarse"]["level"] == "high"
    # a stage whose own result stays 20 deg off is low, even when it did not make things worse
    art, _ = _coarse(stage_run, start, monkeypatch, lambda s: s)
    assert art.summary["stages_confidence"]["coarse"]["level"] == "low"
    assert json.loads(stage_run["run"].alignment_json.read_text())["confidence"]["level"] == "low"


def test_a_near_tie_starts_the_coarse_stage_from_the_best_candidates(stage_run, monkeypatch):
    c, init = stage_run["case"], stage_run["init"]
    ctr = c.building.mean(0)
    wrong = turned(c.T_true, 90.0, c.ground[:3], ctr)
    near = turned(c.T_true, 3.0, c.ground[:3], ctr)
    tie = init.model_copy(deep=True)
    tie.bim_to_sfm, tie.stages = wrong.tolist(), {"init": wrong.tolist()}
    tie.init_candidates = [
        init.init_candidates[0].model_copy(update={"matrix": wrong.tolist(), "score": 0.9}),
        init.init_candidates[1].model_copy(update={"matrix": near.tolist(), "score": 0.89, "rival": True}),
    ]
    tie.summary["stages_confidence"] = {"init": {"level": "low", "margin": 0.01}}
    # the 3DGS phase captures the truth only from a start within a few degrees
    art, calls = _coarse(
        stage_run, tie, monkeypatch, lambda s: c.T_true if sim3.rotation_angle_deg(s, c.T_true) < 5 else s
    )
    assert len(calls) == 2
    assert sim3.rotation_angle_deg(np.asarray(art.bim_to_sfm), c.T_true) < 1e-6
    assert any("multi-start" in n for n in art.summary["coarse"]["notes"])
    # the fresh margin's comparison view by view, for the confidence
    ver = art.history["coarse"]["verification"]
    assert ver["multi_start_views"]["views"] > 1 and np.isfinite(ver["multi_start_views"]["t"])
    # a clear margin: one start only
    tie.summary["stages_confidence"] = {"init": {"level": "high", "margin": 0.5}}
    _, calls = _coarse(stage_run, tie, monkeypatch, lambda s: s)
    assert len(calls) == 1


def test_alignment_json_merges_stages_keeps_the_inverse_and_a_fresh_init_clears_them(tmp_path):
    from bim_align.run_folder import RunFolder

    run = RunFolder(tmp_path / "run")
    T1 = sim3.sim3_matrix(
        0.5, sim3.project_to_so3(np.random.default_rng(0).normal(size=(3, 3))), [1.0, 2.0, 3.0]
    )
    T2 = sim3.sim3_matrix(1.1, np.eye(3), [0.0, 0.0, 1.0]) @ T1
    init = AlignmentArtifact(
        run_dir=str(run.root),
        bim_to_sfm=T1.tolist(),
        stages={"init": T1.tolist()},
        scale=0.5,
        summary={"stages_confidence": {"init": {"level": "low", "score": 0.1}}},
    )
    write_alignment(run, init, "init", fresh=True)
    coarse = init.model_copy(deep=True)
    coarse.bim_to_sfm, coarse.stages = T2.tolist(), {"coarse": T2.tolist()}
    coarse.summary["stages_confidence"] = {"coarse": {"level": "high", "score": 0.9}}
    doc = write_alignment(run, coarse, "coarse")
    assert set(doc["stages"]) == {"init", "coarse"}
    assert set(doc["stages_confidence"]) == {"init", "coarse"}
    np.testing.assert_allclose(np.asarray(doc["sfm_to_bim"]) @ T2, np.eye(4), atol=1e-12)
    assert confidence_of(doc) == {"level": "high", "score": 0.9, "stage": "coarse"}
    assert confidence_of(doc, "init")["level"] == "low"
    # a peer stage (ICP, not chained) adds its matrix and confidence; the top-level one stays bim_to_sfm's
    peer = coarse.model_copy(deep=True)
    peer.stages = {"icp": T1.tolist()}
    peer.summary["stages_confidence"] = {"icp": {"level": "low", "score": 0.2}}
    doc = write_alignment(run, peer, "icp")
    assert confidence_of(doc)["stage"] == "coarse" and confidence_of(doc, "icp")["level"] == "low"
    doc = write_alignment(run, init, "init", fresh=True)
    assert set(read_alignment(run)["stages"]) == {"init"} and confidence_of(doc)["stage"] == "init"
    assert read_alignment(tmp_path / "missing") is None


def test_multi_start_keeps_the_initial_choice_unless_another_start_is_clearly_better(stage_run, monkeypatch):
    """Each start hands on its start when its result verifies worse; another start's result replaces the
    initial choice only when it verifies better by the verification margin (a near tie is no evidence)."""
    c, init = stage_run["case"], stage_run["init"]
    T0 = np.asarray(init.bim_to_sfm)
    ctr, up = c.building.mean(0), c.ground[:3]
    rival_start = turned(T0, 30.0, up, ctr)
    tie = init.model_copy(deep=True)
    tie.init_candidates = [
        init.init_candidates[0].model_copy(update={"matrix": T0.tolist(), "score": 0.9}),
        init.init_candidates[1].model_copy(
            update={"matrix": rival_start.tolist(), "score": 0.89, "rival": True}
        ),
    ]
    tie.summary["stages_confidence"] = {"init": {"level": "low", "margin": 0.01}}
    walked_away, almost = turned(T0, 10.0, up, ctr), turned(T0, 0.3, up, ctr)
    art, calls = _coarse(stage_run, tie, monkeypatch, lambda s: walked_away if np.allclose(s, T0) else almost)
    assert len(calls) == 2
    np.testing.assert_allclose(np.asarray(art.bim_to_sfm), T0)
    tries = art.history["coarse"]["verification"]["tries"]
    assert tries[0]["handed_on_its_start"] and not tries[1]["handed_on_its_start"]
    assert (
        tries[0]["score"] < tries[1]["score"]
    )  # the walked-away result itself verified worse than the rival's
    assert art.history["coarse"]["verification"]["outcome"].startswith("handed on its start")


def test_another_start_whose_refinement_failed_does_not_overrule_the_initial_choice(stage_run, monkeypatch):
    """A rival start that itself verifies better than the initial choice, but whose refinement was handed on,
    brings no new evidence: the initial stage's choice (which may rest on its ground or edge tie-break) stands."""
    c, init = stage_run["case"], stage_run["init"]
    ctr, up = c.building.mean(0), c.ground[:3]
    chosen = turned(c.T_true, 12.0, up, ctr)
    tie = init.model_copy(deep=True)
    tie.bim_to_sfm, tie.stages = chosen.tolist(), {"init": chosen.tolist()}
    tie.init_candidates = [
        init.init_candidates[0].model_copy(update={"matrix": chosen.tolist(), "score": 0.8}),
        init.init_candidates[1].model_copy(update={"matrix": c.T_true.tolist(), "score": 0.9, "rival": True}),
    ]
    tie.summary["stages_confidence"] = {"init": {"level": "low", "margin": -0.1}}
    far = turned(c.T_true, 60.0, up, ctr)
    art, calls = _coarse(stage_run, tie, monkeypatch, lambda s: s if np.allclose(s, chosen) else far)
    assert len(calls) == 2
    np.testing.assert_allclose(np.asarray(art.bim_to_sfm), chosen)
    tries = art.history["coarse"]["verification"]["tries"]
    assert not tries[0]["handed_on_its_start"] and tries[1]["handed_on_its_start"]


def test_an_ambiguity_the_initial_stage_found_is_not_forgotten_by_a_refinement(stage_run, monkeypatch):
    """A stage's own margin compares its refined pose with unrefined rivals; without a multi-start it keeps the
    smallest margin of the stages before it, and the ground/cameras disagreement on up stays a reason."""
    c, init = stage_run["case"], stage_run["init"]
    tie = init.model_copy(deep=True)
    tie.summary["stages_confidence"] = {"init": {"level": "low", "margin": 0.01}}
    art, calls = _coarse(stage_run, tie, monkeypatch, lambda s: c.T_true, multi_start_top=1)
    assert len(calls) == 1
    conf = art.summary["stages_confidence"]["coarse"]
    assert conf["level"] == "low" and conf["margin"] <= 0.01
    assert any("materially different pose" in r for r in conf["reasons"])
    # a clear initial margin: the refined truth is high
    tie.summary["stages_confidence"] = {"init": {"level": "high", "margin": 0.5}}
    art, _ = _coarse(stage_run, tie, monkeypatch, lambda s: c.T_true, multi_start_top=1)
    assert art.summary["stages_confidence"]["coarse"]["level"] == "high"
    # the as-built up directions disagreed at the initial stage: no refinement changes that
    tie.init_search = {
        **tie.init_search,
        "asbuilt_up": {**(tie.init_search.get("asbuilt_up") or {}), "agree": False, "angle_deg": 33.0},
    }
    art, _ = _coarse(stage_run, tie, monkeypatch, lambda s: c.T_true, multi_start_top=1)
    conf = art.summary["stages_confidence"]["coarse"]
    assert conf["level"] == "low" and any("disagree on up by 33 deg" in r for r in conf["reasons"])


def test_pose_shift_px_is_the_displacement_in_the_photos():
    from helpers.geometry import look_at_camera

    from bim_align.align.confidence import pose_shift_px

    cam = look_at_camera("a.jpg", [0.0, -10.0, 0.0], [0.0, 0.0, 0.0], f=500.0, width=640, height=480)
    P = np.random.default_rng(0).uniform(-1, 1, (200, 3)) * [2.0, 0.01, 2.0]  # a wall 10 m in front
    moved = sim3.sim3_matrix(1.0, np.eye(3), [0.02, 0.0, 0.0])  # 2 cm sideways at 10 m, f 500: 1 px
    assert pose_shift_px(np.eye(4), moved, P, [cam]) == pytest.approx(1.0, rel=0.01)
    assert pose_shift_px(moved, moved, P, [cam]) == pytest.approx(0.0, abs=1e-9)
    behind = look_at_camera("b.jpg", [0.0, 10.0, 100.0], [0.0, 20.0, 100.0])
    assert np.isnan(pose_shift_px(np.eye(4), moved, P, [behind]))  # no camera sees the points


def test_subpixel_checks_name_each_check_that_fired():
    from bim_align.align.confidence import subpixel_checks
    from bim_align.align.config import VerifyConfig

    cfg = VerifyConfig(
        max_occluded=0.1, min_mask_iou=0.6, max_refine_shift=0.002, max_refine_scale_change=0.002
    )
    clean = {
        "occluded": 0.02,
        "mask_iou_median": 0.9,
        "refine_shift": 0.001,
        "refine_shift_px": 0.4,
        "refine_scale_change": 0.0005,
    }
    assert subpixel_checks(clean, cfg) == ([], [])
    assert subpixel_checks({}, cfg) == ([], [])  # nothing measured: nothing to say
    names, reasons = subpixel_checks({**clean, "refine_scale_change": -0.004}, cfg)
    assert names == ["refine_scale"] and "-0.40%" in reasons[0]
    names, reasons = subpixel_checks(
        {
            "occluded": 0.3,
            "mask_iou_median": 0.4,
            "refine_shift": 0.005,
            "refine_shift_px": 2.0,
            "refine_scale_change": 0.01,
        },
        cfg,
    )
    assert names == ["occluded", "mask_iou", "refine_shift", "refine_scale"] and len(reasons) == 4


def _fine_confidence(a, start, T, summary=None, verification=None, with_verifier=False):
    """The fine stage's confidence in ``a``'s run folder from ``start`` (the coarse result) to ``T``, with
    ``summary`` as priors/summary.json (removed afterwards: the run folder is the module's); with the stage's
    verifier when ``with_verifier`` (as the pipeline passes it)."""
    from bim_align.align.confidence import stage_confidence, stage_verifier
    from bim_align.io.colmap import read_sparse_model

    run, c, init = a["run"], a["case"], a["init"]
    coarse = init.model_copy(deep=True)
    coarse.bim_to_sfm = np.asarray(start).tolist()
    coarse.stages = {**init.stages, "coarse": np.asarray(start).tolist()}
    coarse.summary["stages_confidence"] = {
        "init": {**init.summary["stages_confidence"]["init"], "margin": 0.5}
    }
    path = run.priors_dir / "summary.json"
    if summary is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(summary))
    try:
        verify = stage_verifier(run, read_sparse_model(run.sfm_dir).cameras, c.vertices, c.faces, coarse)
        return stage_confidence(
            verify(T),
            T,
            coarse,
            0.1,
            verification or {"outcome": "kept its result"},
            verifier=verify if with_verifier else None,
        )
    finally:
        path.unlink(missing_ok=True)


def _views(iou):
    return {
        "views": {
            f"{i:04d}.jpg": {"m0_m1_iou": iou, "m0_evidence": 1.0, "m0_trusted": True} for i in range(24)
        }
    }


def test_a_fine_result_the_evidence_does_not_back_below_a_pixel_is_low_with_its_reason(stage_run):
    c = stage_run["case"]
    T = c.T_true
    clean = _fine_confidence(stage_run, T, T, _views(0.92))
    assert clean["level"] == "high", clean
    facts = clean["subpixel"]["facts"]
    assert clean["subpixel"]["fired"] == [] and facts["refine_shift_px"] == pytest.approx(0.0, abs=1e-9)
    assert (
        facts["mask_iou_median"] == pytest.approx(0.92)
        and facts["occluded"] < InitConfig().verify.max_occluded
    )
    # the fine stage scaled its start up by 2 %: photometric and geometric evidence disagree on the size
    ctr = c.building.mean(0)
    start = sim3.sim3_matrix(1 / 1.02, np.eye(3), ctr - ctr / 1.02) @ T
    conf = _fine_confidence(stage_run, start, T, _views(0.92))
    assert conf["level"] == "low" and "refine_scale" in conf["fired"], conf
    assert any("scale" in r and "+2.00%" in r for r in conf["reasons"])
    # masks that do not agree with the aligned BIM: low, and the reason says where to look
    conf = _fine_confidence(stage_run, T, T, _views(0.3))
    assert conf["level"] == "low" and conf["fired"] == ["mask_iou"], conf
    assert any("priors/masks" in r for r in conf["reasons"])
    # the fine stage turned its start by a degree (0.9 px here): nothing vouches for either pose
    conf = _fine_confidence(stage_run, turned(T, 1.0, c.ground[:3], ctr), T, _views(0.92))
    assert conf["level"] == "low" and conf["fired"] == ["refine_shift"], conf["subpixel"]
    assert conf["subpixel"]["facts"]["refine_shift_px"] > 0.5 and any("px" in r for r in conf["reasons"])


def test_the_verification_referees_the_refine_shift():
    from bim_align.align.confidence import subpixel_checks
    from bim_align.align.config import VerifyConfig

    cfg = VerifyConfig(max_refine_shift=0.00125, refine_shift_t=3.0)
    moved = {"refine_shift": 0.0017, "refine_shift_px": 0.68}
    views = {"refine_shift_wins": 12.0, "refine_shift_views": 12.0}
    assert subpixel_checks(moved, cfg)[0] == ["refine_shift"]  # not compared: the shift alone decides
    # every view prefers the moved result: the geometry vouches for the move
    assert subpixel_checks({**moved, **views, "refine_shift_t": 3.4}, cfg) == ([], [])
    names, reasons = subpixel_checks({**moved, **views, "refine_shift_wins": 8.0, "refine_shift_t": 1.8}, cfg)
    assert names == ["refine_shift"] and "8 of 12 views, t 1.8" in reasons[0]
    off = cfg.model_copy(update={"refine_shift_t": None})
    assert subpixel_checks({**moved, **views, "refine_shift_t": 9.0}, off)[0] == ["refine_shift"]


def test_a_move_the_verification_prefers_view_after_view_is_no_doubt_and_one_away_from_the_truth_is(
    stage_run,
):
    c = stage_run["case"]
    T = c.T_true
    ctr = c.building.mean(0)
    off = turned(T, 1.0, c.ground[:3], ctr)  # 0.9 px from the truth here
    # the fine stage corrected a start a degree off onto the truth: every view prefers its result
    conf = _fine_confidence(stage_run, off, T, _views(0.92), with_verifier=True)
    facts = conf["subpixel"]["facts"]
    assert facts["refine_shift_px"] > 0.5 and facts["refine_shift_t"] >= 3.0, facts
    assert conf["level"] == "high" and conf["subpixel"]["fired"] == [], conf
    # it moved a start at the truth a degree away: the verification prefers the start, the shift counts
    conf = _fine_confidence(stage_run, T, off, _views(0.92), with_verifier=True)
    facts = conf["subpixel"]["facts"]
    assert facts["refine_shift_t"] < 0 and conf["fired"] == ["refine_shift"], conf
    assert any("would settle it" in r for r in conf["reasons"])
    # without the verifier (older callers) the shift alone decides, as before
    assert _fine_confidence(stage_run, off, T, _views(0.92))["fired"] == ["refine_shift"]


def test_the_edge_split_referees_the_refine_shift():
    from bim_align.align.confidence import subpixel_checks
    from bim_align.align.config import VerifyConfig

    cfg = VerifyConfig(max_refine_shift=0.00125, max_edge_split=0.0002)
    moved = {"refine_shift": 0.0017, "refine_shift_px": 0.68}
    assert subpixel_checks(moved, cfg)[0] == ["refine_shift"]  # no polish: the shift alone decides
    # the edges pin the pose the same from both halves of the photos: the disagreement is settled
    assert subpixel_checks({**moved, "edge_split": 0.00013, "edge_split_px": 0.054}, cfg) == ([], [])
    names, reasons = subpixel_checks({**moved, "edge_split": 0.0003, "edge_split_px": 0.12}, cfg)
    assert names == ["refine_shift"] and "0.12 px" in reasons[0] and "do not settle it" in reasons[0]
    # a split alone, with no disagreement to referee, says nothing
    assert subpixel_checks({"refine_shift": 0.001, "edge_split": 0.0005, "edge_split_px": 0.2}, cfg) == (
        [],
        [],
    )


def test_the_fine_stage_edge_polish_facts_reach_the_subpixel_record(stage_run):
    T = stage_run["case"].T_true
    edge = {"outcome": "applied", "shift_px": 0.3, "inlier_rms_px": 0.28, "split_px": 0.5, "split": 0.001}
    conf = _fine_confidence(
        stage_run, T, T, _views(0.92), {"outcome": "kept its result", "edge_polish": edge}
    )
    facts = conf["subpixel"]["facts"]
    assert facts["edge_shift_px"] == 0.3 and facts["edge_split_px"] == 0.5 and facts["edge_split"] == 0.001
    assert conf["level"] == "high" and conf["subpixel"]["fired"] == []  # nothing for the split to referee
    # a rejected polish's split says nothing about the result handed on
    conf = _fine_confidence(
        stage_run,
        T,
        T,
        _views(0.92),
        {"outcome": "kept its result", "edge_polish": {**edge, "outcome": "rejected"}},
    )
    assert "edge_split" not in conf["subpixel"]["facts"] and conf["level"] == "high"
    # an applied polish: the refine-shift checks measure the photometric result it started from, as calibrated
    from bim_align.align.sim3 import perturbation

    Tp = perturbation(0.0, 0.0, 0.05, np.zeros(3), seed=3) @ T
    start_only = {**edge, "split": None, "start_matrix": Tp.tolist()}
    conf = _fine_confidence(
        stage_run, T, T, _views(0.92), {"outcome": "kept its result", "edge_polish": start_only}
    )
    moved = conf["subpixel"]["facts"]["refine_shift_px"]
    rejected = {**start_only, "outcome": "rejected"}
    conf = _fine_confidence(
        stage_run, T, T, _views(0.92), {"outcome": "kept its result", "edge_polish": rejected}
    )
    assert moved > 0.05 and conf["subpixel"]["facts"]["refine_shift_px"] == pytest.approx(0.0, abs=1e-9)


def test_an_edge_polish_the_result_could_not_follow_makes_the_run_low(stage_run):
    from bim_align.align.confidence import EDGE_MOVED_TOO_FAR, EDGE_VERIFIED_WORSE

    T = stage_run["case"].T_true
    base = {"shift_px": 0.79, "inlier_rms_px": 0.28, "start_matrix": T.tolist()}
    for outcome in (EDGE_MOVED_TOO_FAR, EDGE_VERIFIED_WORSE):
        conf = _fine_confidence(
            stage_run,
            T,
            T,
            _views(0.92),
            {"outcome": "kept its result", "edge_polish": {**base, "outcome": outcome}},
        )
        assert conf["level"] == "low" and conf["fired"] == ["edge_disagrees"], conf["subpixel"]
        assert any("0.79 px" in r and "without any mask" in r for r in conf["reasons"])
    # a polish that found the result at its own cost's minimum is no doubt
    at_minimum = {**base, "outcome": "rejected (did not lower its robust edge cost)"}
    conf = _fine_confidence(
        stage_run, T, T, _views(0.92), {"outcome": "kept its result", "edge_polish": at_minimum}
    )
    assert conf["level"] == "high" and "edge_disagrees" not in conf["subpixel"]["facts"], conf["subpixel"]
