"""The real onnxruntime loading and inference paths, with tiny models built by onnx.helper."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_priors_helpers import BUILDING, TREE, make_scene, onnx_conv_segmenter, onnx_depth, onnx_prompt_pair

from bim_align.errors import InputError
from bim_align.priors.config import PriorsConfig
from bim_align.priors.depth import OnnxDepthModel
from bim_align.priors.instances import OnnxPromptSegmenter
from bim_align.priors.masks import iou
from bim_align.priors.segmentation import OnnxSemanticSegmenter, PromptBackgroundSegmenter, background_ids
from bim_align.priors.stage import validate_models

MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
# class colours of the test scene (RGB) and the names a model would give them
COLORS = {
    "sky": (150, 190, 235),
    "building": (170, 160, 150),
    "earth, ground": (120, 95, 60),
    "tree": (40, 120, 40),
}


def _norm(rgb) -> np.ndarray:
    return (np.asarray(rgb, float) / 255 - MEAN) / STD


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("onnx_scene"), n_views=3)


def _rgb(scene, name):
    return cv2.imread(str(scene.root / "images" / name))[..., ::-1].copy()


def _nearest_colour_conv(tmp: Path, hw):
    # logit_c = mu_c . x - |mu_c|^2 / 2: the nearest class colour wins (a linear classifier)
    mu = np.stack([_norm(c) for c in COLORS.values()])
    return onnx_conv_segmenter(tmp / "seg.onnx", mu, -0.5 * (mu**2).sum(1), hw=hw)


def test_semantic_segmenter_runs_the_model_and_takes_the_background_complement(scene, tmp_path):
    model = _nearest_colour_conv(tmp_path, (120, 160))
    classes = tmp_path / "classes.json"
    classes.write_text(json.dumps(list(COLORS)))
    seg = OnnxSemanticSegmenter(model, classes, ["dirt", "sky", "tree", "car"])
    assert sorted(seg.bg) == [0, 2, 3]  # "dirt" matched "earth, ground" through its synonyms; no car class
    for name in list(scene.cameras)[:2]:
        m0 = seg.segment(_rgb(scene, name), name)
        assert m0.shape == scene.labels[name].shape and m0.dtype == bool
        assert iou(m0, scene.labels[name] == BUILDING) > 0.9
    # the logits are the model's, at its (half) output resolution
    assert seg.logits(_rgb(scene, name)).shape == (4, 60, 80)


def test_semantic_segmenter_resizes_to_a_static_model_size(scene, tmp_path):
    model = _nearest_colour_conv(tmp_path, (64, 64))  # input size differs from the 160x120 photos
    seg = OnnxSemanticSegmenter(
        model, {0: "sky", 1: "building", 2: "ground", 3: "tree"}, ["sky", "dirt", "tree"]
    )
    name = next(iter(scene.cameras))
    assert seg.hw == (64, 64)
    assert iou(seg.segment(_rgb(scene, name), name), scene.labels[name] == BUILDING) > 0.8


def test_prompt_segmenter_encoder_decoder(scene, tmp_path):
    vocab = list(COLORS)
    enc, dec = onnx_prompt_pair(
        tmp_path / "enc.onnx",
        tmp_path / "dec.onnx",
        np.stack([_norm(c) for c in COLORS.values()]),
        hw=(120, 160),
    )
    (tmp_path / "vocab.json").write_text(json.dumps(vocab))
    inst = OnnxPromptSegmenter(enc, dec, tmp_path / "vocab.json")
    name = next(iter(scene.cameras))
    img = _rgb(scene, name)
    assert inst.prompt_ids(["tree", "crane", "dirt"]) == [3, 2]  # crane is not in the export: skipped
    trees = inst.instances(img, ["tree"])
    assert len(trees) == 1 and iou(trees[0], scene.labels[name] == TREE) > 0.9
    m0 = PromptBackgroundSegmenter(inst, ["sky", "dirt", "tree", "crane"]).segment(img, name)
    assert iou(m0, scene.labels[name] == BUILDING) > 0.9


def test_depth_model_output_is_the_network_output_at_image_size(tmp_path):
    model = onnx_depth(tmp_path / "depth.onnx", [1.0, 0.0, 0.0], 2.0)
    dm = OnnxDepthModel(model, input_size=(56, 70))
    assert dm.hw == (56, 70)  # dynamic model: the configured size is used
    img = np.zeros((30, 40, 3), np.uint8)
    img[:, 20:, 0] = 255
    out = dm.predict(img)
    assert out.shape == (30, 40)
    left, right = (0 - MEAN[0]) / STD[0] + 2, (1 - MEAN[0]) / STD[0] + 2
    assert out[:, :15] == pytest.approx(left, abs=1e-4) and out[:, 25:] == pytest.approx(right, abs=1e-4)


def _write(p: Path, text: str) -> Path:
    p.write_text(text)
    return p


def test_validate_models_names_the_bad_file(tmp_path):
    ok_seg = _nearest_colour_conv(tmp_path, (32, 32))
    classes = _write(tmp_path / "c.json", json.dumps(list(COLORS)))
    good = PriorsConfig(
        segmentation_model=str(ok_seg),
        segmentation_classes=str(classes),
        depth_model=str(onnx_depth(tmp_path / "d.onnx", [1, 0, 0], 0)),
    )
    checked = validate_models(good)
    assert set(checked) == {"segmentation_model", "segmentation_classes", "depth_model"}
    # no user files: the defaults read only the surface M0's gate shipped with the package
    assert set(validate_models(PriorsConfig())) == {"surface_gate_model", "surface_gate_classes"}
    assert validate_models(PriorsConfig(surface_gate_model=None)) == {}

    missing = tmp_path / "nope.onnx"
    with pytest.raises(InputError, match=str(missing)):
        validate_models(PriorsConfig(depth_model=str(missing)))
    junk = _write(tmp_path / "junk.onnx", "this is not a protobuf at all \x00\x01" * 10)
    with pytest.raises(InputError, match="junk.onnx.*not an ONNX"):
        validate_models(PriorsConfig(depth_model=str(junk)))
    # a segmentation model used as a depth model is fine (rank 4 out); a rank-2 output is not
    import onnx
    from onnx import TensorProto, helper

    g = helper.make_graph(
        [helper.make_node("Flatten", ["x"], ["y"])],
        "f",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 8])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 192])],
    )
    flat = tmp_path / "flat.onnx"
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(flat))
    with pytest.raises(InputError, match="flat.onnx.*rank 2"):
        validate_models(PriorsConfig(depth_model=str(flat)))
    with pytest.raises(InputError, match="flat.onnx.*rank 2"):
        validate_models(PriorsConfig(segmentation_model=str(flat), segmentation_classes=str(classes)))
    # class map that matches no background class, and one naming more classes than the model has
    with pytest.raises(InputError, match="background"):
        validate_models(
            good.model_copy(update={"segmentation_classes": str(_write(tmp_path / "x.json", '["a","b"]'))})
        )
    many = _write(tmp_path / "many.json", json.dumps({str(i): "sky" for i in range(10)}))
    with pytest.raises(InputError, match="outputs 4 classes"):
        validate_models(good.model_copy(update={"segmentation_classes": str(many)}))
    with pytest.raises(InputError, match="instance_vocabulary"):
        validate_models(PriorsConfig(instance_encoder=str(ok_seg), instance_decoder=str(ok_seg)))


def test_background_synonyms_match_ade20k_style_names():
    ade = {
        2: "sky",
        4: "tree",
        6: "road;route",
        13: "earth;ground",
        17: "plant;flora;plant;life",
        20: "car;auto",
        32: "fence;fencing",
        1: "building;edifice",
        0: "wall",
    }
    ids = background_ids(ade, ["dirt", "bush", "tree", "car", "sky", "road", "fence"])
    assert sorted(ids) == [2, 4, 6, 13, 17, 20, 32]
