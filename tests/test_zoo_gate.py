"""The learned gate of the surface M0: the shipped network on a zoo site it was not trained on, and the
training script end to end (a few steps), so a broken export or a junk weights file fails here."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from helpers.benchmarks import load_script

from bim_align.priors.config import PriorsConfig
from bim_align.priors.masks import iou
from bim_align.priors.segmentation import surface_gate
from bim_align.synthetic import load_survey
from bim_align.synthetic.zoo import generate_zoo_survey, resolve_synth_config

ROOT = Path(__file__).resolve().parents[1]


def _script():
    return load_script(ROOT / "scripts" / "train_zoo_segmenter.py", "train_zoo_segmenter")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """Zoo tuning seed 10 (a U-shaped courtyard with a crane: not among the gate's training seeds 12-71),
    8 photos at the quick preset's 320 x 240."""
    d = tmp_path_factory.mktemp("gate") / "zoo10"
    generate_zoo_survey(d, 10, resolve_synth_config(None, "quick").model_copy(update={"n_images": 8}))
    return d


def test_the_shipped_gate_finds_the_building_on_a_zoo_site_it_was_not_trained_on(site):
    import cv2

    sv = load_survey(site)
    gate = surface_gate(PriorsConfig())
    b = sv.label_id("building")
    ious, kept_clutter = [], []
    for name in sv.image_names:
        img = cv2.cvtColor(cv2.imread(str(sv.images_dir / name)), cv2.COLOR_BGR2RGB)
        m = gate.background_margin(img) < 0
        lab = sv.labels(name)
        ious.append(iou(m, lab == b))
        clutter = np.isin(lab, [sv.label_id(k) for k in ("ground", "sky")])
        kept_clutter.append(m[clutter].mean())
    assert np.mean(ious) > 0.75, ious
    assert np.mean(kept_clutter) < 0.1  # ground and sky are vetoed


def test_the_training_script_exports_a_gate_the_m0_stage_loads(site, tmp_path):
    from bim_align.priors.model_choice import validate_models

    mod = _script()
    X, Y = mod.load_images([site])
    assert X.shape == (8, 240, 320, 3) and Y.shape == (8, 240, 320) and 0 < Y.mean() < 1
    net, _ = mod.train(X, Y, iterations=3, batch=2)
    out = tmp_path / "g.onnx"
    mod.export(net, out)  # compares onnxruntime's logits with torch's
    cfg = PriorsConfig(surface_gate_model=str(out))
    assert validate_models(cfg)["surface_gate_model"] == str(out.resolve())
    assert surface_gate(cfg).background_margin(X[0]).shape == (240, 320)


def test_the_training_script_refuses_validation_seeds(tmp_path):
    with pytest.raises(SystemExit):
        _script().main(["--work", str(tmp_path), "--train-seeds", "12", "1003", "--eval-seeds"])
