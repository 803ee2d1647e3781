"""Mask IoU against the ground-truth building labels of synthetic surveys (see benchmarks/masks.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bim_align.priors.config import PriorsConfig
from bim_align.priors.masks import iou, read_mask
from bim_align.priors.segmentation import SyntheticLabelSegmenter
from bim_align.priors.stage import run_m0_and_depth, run_refined_masks
from bim_align.priors.synthetic_inputs import run_folder_from_survey


def _mean_iou(root: Path, kind: str, sv) -> float:
    b = sv.label_id("building")
    return float(
        np.mean(
            [
                iou(read_mask(root / "priors" / "masks" / kind / f"{Path(n).stem}.png"), sv.labels(n) == b)
                for n in sv.image_names
            ]
        )
    )


def _ious(survey_dir: Path, run_dir: Path, stub: bool, seed: int, **kw) -> dict[str, float]:
    from bim_align.synthetic import load_survey

    sv = load_survey(survey_dir)
    inp = run_folder_from_survey(survey_dir, run_dir, seed=seed, **kw)
    cfg = PriorsConfig()
    seg = SyntheticLabelSegmenter(survey_dir) if stub else None
    pri = run_m0_and_depth(inp.survey, inp.recon, inp.dense, inp.building, cfg, inp.run, segmenter=seg)
    assert pri.segmenter == ("synthetic_labels" if stub else "surface")
    assert pri.summary["n_depth_ok"] == len(sv.image_names)  # true depth calibrates in every view
    run_refined_masks(inp.survey, inp.recon, inp.bim, inp.alignment, pri, cfg, inp.run, stage="coarse")
    out = {k: _mean_iou(inp.run.root, k, sv) for k in ("M0", "M1", "M2", "M3")}
    log = json.loads(inp.run.run_json.read_text())
    assert log["priors"]["segmenter"] == pri.segmenter and log["priors"]["depth_source"] == "dense_depth_maps"
    return out


@pytest.fixture(scope="module")
def tiny_survey(tmp_path_factory) -> Path:
    from bim_align.synthetic.config import SynthConfig
    from bim_align.synthetic.generate import generate_survey

    d = tmp_path_factory.mktemp("tiny_survey")
    generate_survey(
        d, seed=1, cfg=SynthConfig(n_images=6, width=160, height=120, supersample=1, atlas_size=512)
    )
    return d


@pytest.mark.parametrize("stub", [False, True], ids=["surface", "synthetic_labels"])
def test_masks_on_a_tiny_synthetic_survey(tiny_survey, tmp_path, stub):
    r = _ious(
        tiny_survey,
        tmp_path / "run",
        stub,
        seed=1,
        building_points=15000,
        site_points=40000,
        sparse_points=3000,
    )
    print(stub, r)
    if stub:
        assert r["M0"] == 1.0
    else:
        assert r["M0"] > 0.8, r
    assert r["M1"] > 0.8, r
    assert r["M3"] >= r["M1"], r


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_masks_on_quick_synthetic_surveys(tmp_path, seed):
    from bim_align.synthetic.config import PRESETS, SynthConfig
    from bim_align.synthetic.generate import generate_survey

    sdir = tmp_path / "survey"
    generate_survey(sdir, seed=seed, cfg=SynthConfig(**PRESETS["quick"]["synth"]), preset="quick")
    default = _ious(sdir, tmp_path / "run_default", False, seed)
    stub = _ious(sdir, tmp_path / "run_stub", True, seed)
    print(f"seed {seed}: default {default}  stub {stub}")
    assert default["M0"] > 0.9 and stub["M0"] == 1.0
    assert default["M3"] >= default["M1"] and stub["M3"] >= stub["M1"]
    assert stub["M3"] > 0.9 and stub["M3"] - stub["M1"] > 0.05  # M0 removes the occluders M1 covers
