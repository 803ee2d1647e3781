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


def _left_half_gate(path: Path, hw=(120, 160)) -> Path:
    """A gate that calls the left half of every photo 'not building' and the right half 'building'
    (constant logits: a zero 1x1 conv plus a fixed spatial pattern), with its class map beside it."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    h, w = hw[0] // 2, hw[1] // 2
    pattern = np.zeros((1, 2, h, w), np.float32)
    pattern[0, 0, :, : w // 2] = 4.0  # 'not building' on the left
    pattern[0, 1, :, w // 2 :] = 4.0  # 'building' on the right
    inits = [
        numpy_helper.from_array(np.zeros((2, 3, 1, 1), np.float32), "W"),
        numpy_helper.from_array(np.zeros(2, np.float32), "B"),
        numpy_helper.from_array(pattern, "P"),
    ]
    nodes = [
        helper.make_node("Conv", ["pixel_values", "W", "B"], ["full"]),
        helper.make_node("AveragePool", ["full"], ["half"], kernel_shape=[2, 2], strides=[2, 2]),
        helper.make_node("Add", ["half", "P"], ["logits"]),
    ]
    g = helper.make_graph(
        nodes,
        "left",
        [helper.make_tensor_value_info("pixel_values", TensorProto.FLOAT, [1, 3, *hw])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [1, 2, h, w])],
        inits,
    )
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    path.with_suffix(".classes.json").write_text(json.dumps(["not building", "building"]))
    return path


def test_m3_drops_the_m1_pixels_the_gate_calls_not_building_where_the_depth_is_in_front(
    tiny_survey, tmp_path
):
    """``priors.m3_gate_evidence``: where the gate calls the photo not building and the view's dense depth lies
    1 % in front of the BIM (an occluder the 3 % depth tolerance cannot see), M3 loses M1's pixels that M0
    lacks; without the rule it keeps most of them, and where the depth agrees with the BIM (the gate's own
    mistake on the building) the call alone cuts no more than the depth's own evidence does."""
    from bim_align.synthetic import load_survey

    sv = load_survey(tiny_survey)
    gate = _left_half_gate(tmp_path / "left.onnx")
    left = {}
    for tag, on, occluder in (("rule", True, True), ("no_rule", False, True), ("no_occluder", True, False)):
        inp = run_folder_from_survey(
            tiny_survey, tmp_path / tag, seed=1, building_points=15000, site_points=40000, sparse_points=3000
        )
        cfg = PriorsConfig(surface_gate_model=str(gate), m3_gate_evidence=on)
        pri = run_m0_and_depth(inp.survey, inp.recon, inp.dense, inp.building, cfg, inp.run)
        if occluder:  # the dense depth of the photos' left half 1 % nearer than what they see
            for f in (inp.run.dense_dir / "depth").glob("*.npy"):
                z = np.load(f)
                z[:, : z.shape[1] // 2] *= 0.99
                np.save(f, z)
        run_refined_masks(inp.survey, inp.recon, inp.bim, inp.alignment, pri, cfg, inp.run, stage="coarse")
        root = inp.run.root / "priors" / "masks"
        m0l = m1l = m3l = 0
        for n in sv.image_names:
            stem = Path(n).stem
            m0, m1, m3 = (read_mask(root / k / f"{stem}.png") for k in ("M0", "M1", "M3"))
            w = m1.shape[1] // 2 - 2  # clear of the pattern's edge after the bilinear upsampling
            m0l, m1l, m3l = m0l + m0[:, :w].sum(), m1l + m1[:, :w].sum(), m3l + m3[:, :w].sum()
        assert m0l == 0 and m1l > 500  # the gate vetoes M0's left half; the BIM covers it
        left[tag] = m3l / m1l
    assert left["rule"] < 0.08 and left["no_rule"] > 0.5 and left["no_occluder"] > 0.5, left
