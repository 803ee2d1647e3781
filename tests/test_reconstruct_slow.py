"""Slow reconstruction checks (``--runslow``): all 8 real photos, synthetic quick seeds 0-4."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_reconstruct import HJ, gt_cameras

from bim_align.config import preset
from bim_align.io.colmap import read_sparse_model
from bim_align.io.images import scan_survey
from bim_align.priors.building_vote import extract_building
from bim_align.reconstruct.config import SfmConfig
from bim_align.reconstruct.dense import run_dense
from bim_align.reconstruct.quality import camera_center_errors
from bim_align.reconstruct.sfm import run_sfm
from bim_align.run_folder import RunFolder

pytestmark = pytest.mark.slow


def test_real_herz_jesus_all_register_within_2cm(shared_data: Path, tmp_path: Path):
    src = shared_data / HJ
    run = RunFolder(tmp_path / "run")
    survey = scan_survey(src / "images", run.root)
    recon = run_sfm(survey, SfmConfig(), run)
    assert recon.registered == 8 == recon.total
    model = read_sparse_model(run.sfm_dir)
    _, errs = camera_center_errors(model.cameras, gt_cameras(src))
    assert max(errs.values()) < 0.02, errs  # metres, after a Sim(3) from centres and orientations


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_synthetic_quick_reconstruction(seed: int, tmp_path: Path):
    import torch

    from bim_align.reconstruct.synthetic_eval import evaluate_reconstruction
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.generate import generate_survey

    torch.set_num_threads(1)
    cfg = preset("quick")
    generate_survey(tmp_path / "survey", seed, cfg.synth, "quick")
    survey = load_survey(tmp_path / "survey")
    run = RunFolder(tmp_path / "run")
    scan = scan_survey(survey.images_dir, run.root)
    recon = run_sfm(scan, cfg.sfm, run)
    assert recon.registered == recon.total == len(survey.cameras)
    dense = run_dense(scan, recon, cfg.dense, run)
    assert dense.summary["cpu_s"] < 300  # CPU seconds; wall time depends on the machine's load
    extract_building(dense, recon, cfg.building, run, scan)
    q = evaluate_reconstruction(run.root, survey, tol_rel=0.005)
    times = {k: dense.summary.get(k) for k in ("wall_s", "cpu_s", "sweep_s", "consistency_s", "fusion_s")}
    print(f"seed {seed}: sfm {recon.summary}, dense {times}, quality {q}")
    assert q["dense_median_dist_rel_diag"] <= 0.005
    assert q["coverage"] >= 0.5
    assert q["building_precision"] >= 0.9
    assert q["building_recall"] >= 0.8
    assert np.isfinite(q["camera_center_err_rel_diag_max"])
