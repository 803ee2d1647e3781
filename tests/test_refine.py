"""Coarse and fine stage functions over a run folder, and (slow) the synthetic-survey accuracy tests."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from test_report_support import write_colmap
from test_trainer import make_scene, reprojection_px

from bim_align.align.config import IcpConfig, TrainConfig
from bim_align.align.gaussians import sample_surface
from bim_align.align.refine import load_mesh, refine_alignment, run_coarse, run_fine, views_from_synthetic
from bim_align.align.sim3 import perturbation
from bim_align.artifacts import AlignmentArtifact, BimArtifact, PriorsArtifact, SurveyArtifact
from bim_align.config import resolve_config
from bim_align.errors import DivergenceError, InputError
from bim_align.io.bim import load_bim
from bim_align.io.config import BimConfig
from bim_align.run_folder import RunFolder, write_json_atomic


@pytest.fixture(scope="module")
def toy_run(tmp_path_factory: pytest.TempPathFactory):
    """A run folder: photos, a COLMAP model of the true cameras, the BIM, M0 masks, inverse depth, a perturbed init."""
    torch.set_num_threads(1)
    V, F, views = make_scene()
    root = tmp_path_factory.mktemp("refine_run")
    run = RunFolder(root / "run")
    img_dir = root / "images"
    img_dir.mkdir()
    (run.mask_dir("M0")).mkdir(parents=True)
    run.depth_dir.mkdir(parents=True)
    for v in views:
        cv2.imwrite(
            str(img_dir / v.camera.name),
            cv2.cvtColor((v.image * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR),
        )
        cv2.imwrite(
            str(run.mask_dir("M0") / f"{Path(v.camera.name).stem}.png"), (v.mask * 255).astype(np.uint8)
        )
        np.save(run.depth_dir / f"{Path(v.camera.name).stem}.npy", v.inv_depth)
    write_colmap([v.camera for v in views], run.sfm_dir)
    trimesh.Trimesh(V, F, process=False).export(root / "building.ply")
    bim = load_bim([str(root / "building.ply")], BimConfig(units="m"), run)  # bim/mesh.npz, float64
    survey = SurveyArtifact(run_dir=str(run.root), image_dir=str(img_dir))
    priors = PriorsArtifact(
        run_dir=str(run.root), mask_dirs={"M0": "priors/masks/M0"}, depth_dir="priors/depth"
    )
    pts = sample_surface(V, F, 2000, seed=5).points
    T0 = perturbation(5.0, 0.05, 0.4, pts.mean(0))
    init = AlignmentArtifact(
        run_dir=str(run.root),
        bim_to_sfm=T0.tolist(),
        stages={"init": T0.tolist()},
        scale=float(np.cbrt(np.linalg.det(T0[:3, :3]))),
        units={"bim": "m"},
    )
    write_json_atomic(run.alignment_json, {"bim_to_sfm": init.bim_to_sfm, "stages": init.stages})
    return {
        "run": run,
        "survey": survey,
        "bim": bim,
        "priors": priors,
        "init": init,
        "views": views,
        "pts": pts,
    }


def test_coarse_then_fine_write_composed_stages(toy_run) -> None:
    r = toy_run
    coarse_cfg = TrainConfig(
        n_points=3000,
        iterations=100,
        views_per_step=3,
        lr_start=0.02,
        lr_end=0.002,
        warmup_steps=20,
        mask="M0",
        early_stop_window=0,
    )
    steps = []
    a1 = run_coarse(
        r["survey"],
        None,
        r["bim"],
        r["init"],
        r["priors"],
        coarse_cfg,
        r["run"],
        progress=lambda s, n, info: steps.append(s),
    )
    assert (
        steps[-1] == 100 and a1.summary["coarse"]["mask"] == "M0" and a1.summary["coarse"]["depth"] == "yes"
    )
    fine_cfg = TrainConfig(
        n_points=4000,
        iterations=40,
        views_per_step=2,
        lr_start=5e-3,
        lr_end=5e-4,
        warmup_steps=10,
        mask="M3",
        early_stop_window=0,
    )
    with_m3 = r["priors"].model_copy(update={"mask_dirs": {"M0": "priors/masks/M0", "M3": "priors/masks/M0"}})
    a2 = run_fine(r["survey"], None, r["bim"], a1, with_m3, fine_cfg, r["run"])
    data = json.loads(r["run"].alignment_json.read_text())
    assert set(data["stages"]) == {"init", "coarse", "fine"}
    np.testing.assert_allclose(data["bim_to_sfm"], data["stages"]["fine"])
    np.testing.assert_allclose(data["stages"]["coarse"], a1.bim_to_sfm)
    assert a2.summary["fine"]["mask"] == "M3"
    e = {
        k: reprojection_px(np.asarray(data["stages"][k]), r["views"], r["pts"])
        for k in ("init", "coarse", "fine")
    }
    assert e["coarse"] < 0.3 * e["init"]
    assert e["fine"] < 0.25  # px at 80x60 (1 px at 320x240); the accuracy tests are the slow synthetic ones
    assert len(a2.history["fine"]["loss"]) == 40 and a2.history["coarse"]["steps"] == 100
    assert set(data["history"]) == {"coarse", "fine"} and len(data["history"]["fine"]["loss"]) == 40
    assert a2.scale == pytest.approx(float(np.cbrt(np.linalg.det(np.asarray(a2.bim_to_sfm)[:3, :3]))))
    assert "coarse" not in r["run"].read_log().get("stages", {})  # the orchestrator records stages, once
    # priors without M3: the fine stage says so, trains unmasked, and the silhouette terms are off
    a3 = run_fine(
        r["survey"], None, r["bim"], a1, r["priors"], fine_cfg.model_copy(update={"iterations": 2}), r["run"]
    )
    assert "no M3" in a3.summary["fine"]["mask"] and a3.summary["fine"]["steps"] == 2
    assert any("silhouette term off" in n for n in a3.summary["fine"]["notes"])
    # the quick fine preset drops the silhouette term only for masks from the projected-cloud segmenter
    quick_fine = resolve_config("quick", None).fine.model_copy(update={"iterations": 2, "n_points": 500})
    for segmenter, expected in (("projected_cloud", 0.0), ("synthetic_labels", quick_fine.lambda_silhouette)):
        pri = with_m3.model_copy(update={"segmenter": segmenter})
        a4 = run_fine(r["survey"], None, r["bim"], a1, pri, quick_fine, r["run"])
        assert a4.summary["fine"]["lambda_silhouette"] == expected
    assert quick_fine.lambda_silhouette > 0


def test_divergence_keeps_the_previous_alignment(toy_run) -> None:
    r = toy_run
    before = r["run"].alignment_json.read_text()
    bad = TrainConfig(
        n_points=500,
        iterations=30,
        views_per_step=1,
        lr_start=3.0,
        lr_end=3.0,
        warmup_steps=0,
        max_restarts=0,
        max_scale_change=1.2,
        early_stop_window=0,
        mask="M0",
    )
    with pytest.raises(DivergenceError):
        run_coarse(r["survey"], None, r["bim"], r["init"], r["priors"], bad, r["run"])
    assert r["run"].alignment_json.read_text() == before


# --- synthetic surveys with ground-truth cameras (slow) ---------------------------------------------------


def _survey(tmp: Path, seed: int):
    from bim_align.config import resolve_config
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.generate import generate_survey

    out = tmp / f"synth{seed}"
    generate_survey(out, seed=seed, cfg=resolve_config("quick", None).synth, preset="quick")
    return load_survey(out)


def _errors(sv, V, F, T):
    pts = sample_surface(V, F, 3000, seed=7).points
    views = views_from_synthetic(sv, use_depth=False)
    s = np.cbrt(np.linalg.det(T[:3, :3])) / np.cbrt(np.linalg.det(sv.bim_to_world[:3, :3]))
    return reprojection_px(T, views, pts, sv.bim_to_world), s - 1.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fine_stage_is_stationary_at_the_truth(tmp_path: Path, seed: int) -> None:
    """The bias test: ground-truth cameras, started at the true transform, quick fine settings."""
    from bim_align.config import resolve_config

    torch.set_num_threads(1)
    sv = _survey(tmp_path, seed)
    V, F = load_mesh(sv.bim_path)
    cfg = resolve_config("quick", None).fine.model_copy(update={"mask": "M0", "early_stop_window": 0})
    out = refine_alignment(V, F, sv.bim_to_world, views_from_synthetic(sv), cfg)
    px, ds = _errors(sv, V, F, out.matrix)
    print(f"seed {seed}: drift {px:.3f} px, scale {100 * ds:+.3f} %")
    assert px < 0.2 and abs(ds) < 0.002


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_quick_coarse_and_fine_converge_from_a_perturbed_start(tmp_path: Path, seed: int) -> None:
    """8 deg, 8 %, 0.4 m with ground-truth cameras -> under 1 px at 320x240, in under 10 minutes."""
    from bim_align.config import resolve_config

    torch.set_num_threads(1)
    sv = _survey(tmp_path, seed)
    V, F = load_mesh(sv.bim_path)
    cfg = resolve_config("quick", None)
    centre = (
        sample_surface(V, F, 3000, seed=7).points @ sv.bim_to_world[:3, :3].T + sv.bim_to_world[:3, 3]
    ).mean(0)
    T = perturbation(8.0, 0.08, 0.4, centre, seed=seed + 1) @ sv.bim_to_world
    views = views_from_synthetic(sv)
    start, _ = _errors(sv, V, F, T)
    t0 = time.perf_counter()
    T = refine_alignment(V, F, T, views, cfg.coarse.model_copy(update={"mask": "M0"})).matrix
    coarse, _ = _errors(sv, V, F, T)
    T = refine_alignment(V, F, T, views, cfg.fine.model_copy(update={"mask": "M0"})).matrix
    wall = time.perf_counter() - t0
    fine, ds = _errors(sv, V, F, T)
    print(
        f"seed {seed}: {start:.2f} -> coarse {coarse:.2f} -> fine {fine:.2f} px, scale {100 * ds:+.2f} %, {wall:.0f} s"
    )
    assert start > 4.0 and coarse < start and fine < coarse
    assert fine < 1.0 and wall < 600


def test_stages_pass_the_configured_icp_settings_to_the_polish(toy_run, monkeypatch) -> None:
    from bim_align.align import refine

    r = toy_run
    seen = []

    def polish(T, V, F, run, cfg, *, icp_cfg=None):
        seen.append(icp_cfg)
        return T, {"outcome": "skipped: recorded"}

    monkeypatch.setattr(refine, "_icp_polish", polish)
    cfg = TrainConfig(
        n_points=500,
        iterations=2,
        views_per_step=1,
        warmup_steps=0,
        early_stop_window=0,
        mask="M0",
        icp_polish=True,
    )
    icp = IcpConfig(max_iterations=7, coarse_fractions=[])
    a1 = run_coarse(r["survey"], None, r["bim"], r["init"], r["priors"], cfg, r["run"], icp_cfg=icp)
    run_fine(
        r["survey"],
        None,
        r["bim"],
        a1,
        r["priors"],
        cfg.model_copy(update={"mask": "none"}),
        r["run"],
        icp_cfg=icp,
    )
    run_coarse(r["survey"], None, r["bim"], r["init"], r["priors"], cfg, r["run"])
    assert seen == [icp, icp, None]  # None: the polish falls back to IcpConfig() defaults, as before


def test_the_stages_read_the_float64_bim_and_name_a_missing_one(toy_run) -> None:
    from bim_align.align.refine import stage_mesh

    r = toy_run
    V, F = stage_mesh(r["bim"])
    assert V.dtype == np.float64 and F.dtype == np.int64 and len(F) == r["bim"].n_faces
    only_ply = BimArtifact(run_dir=str(r["run"].root))
    only_ply.add_file("mesh", r["run"].root / "bim" / "bim.ply")
    with pytest.raises(InputError, match="no mesh.npz.*re-run the BIM stage"):
        run_coarse(r["survey"], None, only_ply, r["init"], r["priors"], TrainConfig(iterations=1), r["run"])


def test_the_fine_stage_keeps_its_3dgs_result_beside_the_edge_polished_one(toy_run) -> None:
    r = toy_run
    cfg = TrainConfig(
        n_points=500,
        iterations=2,
        views_per_step=1,
        warmup_steps=0,
        early_stop_window=0,
        mask="none",
        edge_polish=True,
    )
    a = run_fine(r["survey"], None, r["bim"], r["init"], r["priors"], cfg, r["run"])
    data = json.loads(r["run"].alignment_json.read_text())
    assert {"fine", "fine_3dgs"} <= set(data["stages"])
    rec = data["history"]["fine"]["edge_polish"]
    assert rec["samples"] > 0 and "cost_start" in rec and "per_view" in rec
    assert any(n.startswith("edge polish: ") for n in a.summary["fine"]["notes"])
    moved = not np.allclose(data["stages"]["fine"], data["stages"]["fine_3dgs"])
    assert moved == (rec["outcome"] == "applied")
    np.testing.assert_allclose(data["bim_to_sfm"], data["stages"]["fine"])


def test_a_stage_that_leaves_out_not_built_elements_trains_and_polishes_on_the_rest(
    toy_run, monkeypatch
) -> None:
    """``leave_out_not_built``: the faces ``progress.stage.not_built_faces`` names at the stage's start pose
    are not in the mesh the stage trains and polishes on (here: read for the ICP polish), and the
    stage says how much it left out; off, the whole BIM is used."""
    from bim_align.align import refine
    from bim_align.progress import stage as progress_stage

    r = toy_run
    n_faces = len(refine.stage_mesh(r["bim"])[1])
    starts, seen = [], []

    def not_built(run, bim, T, **kw):
        starts.append(np.asarray(T))
        drop = np.zeros(n_faces, bool)
        drop[: n_faces // 3] = True
        return drop, {"not_built_elements": 2, "elements": 6, "faces": int(drop.sum()), "area_fraction": 0.3}

    def polish(T, V, F, run, cfg, *, icp_cfg=None):
        seen.append(len(F))
        return T, {"outcome": "skipped: recorded"}

    monkeypatch.setattr(progress_stage, "not_built_faces", not_built)
    monkeypatch.setattr(refine, "_icp_polish", polish)
    cfg = TrainConfig(
        n_points=500, iterations=2, views_per_step=1, warmup_steps=0, early_stop_window=0, icp_polish=True
    )
    a = run_coarse(
        r["survey"],
        None,
        r["bim"],
        r["init"],
        r["priors"],
        cfg.model_copy(update={"leave_out_not_built": True}),
        r["run"],
    )
    assert seen[-1] == n_faces - n_faces // 3
    assert np.allclose(starts[-1], np.asarray(r["init"].bim_to_sfm))  # judged at the stage's start
    notes = a.summary["coarse"].get("notes", [])
    assert any("left out 2 of 6 BIM elements" in n for n in notes), notes
    run_coarse(r["survey"], None, r["bim"], r["init"], r["priors"], cfg, r["run"])
    assert seen[-1] == n_faces and len(starts) == 1
