"""scripts/export_segmenter.py: tiny torch modules with SegFormer's and CLIPSeg's conventions, exported by the
script's functions and run through the pipeline's own ``onnx`` and ``onnx_prompt`` segmenters (no transformers)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from helpers.benchmarks import load_script
from torch import nn

from bim_align.priors.config import PriorsConfig
from bim_align.priors.segmentation import OnnxSemanticSegmenter, SegmenterInputs, build_segmenter

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "export_segmenter.py"
MEAN = np.array([0.485, 0.456, 0.406])
STD = np.array([0.229, 0.224, 0.225])
# class colours (RGB in [0,1]) and their ADE20K-style names: "building" is the only non-background class
PALETTE = {"sky": (0.55, 0.75, 0.95), "building": (0.6, 0.6, 0.6), "tree": (0.15, 0.45, 0.15)}
H, W = 96, 128  # the photo; the model runs at 64 x 64 (another size and aspect: the resize is exercised)
BOX = (slice(24, 72), slice(32, 88))  # the building, on sky, with a strip of trees below it
BAND = 4  # px either side of a region edge left free: half a logit cell (1/4 of 64 px -> 8 photo px / cell)


@pytest.fixture(scope="module")
def export():
    return load_script(SCRIPT, "export_segmenter")


def _photo() -> tuple[np.ndarray, np.ndarray]:
    img = np.empty((H, W, 3), np.float64)
    img[:] = PALETTE["sky"]
    img[84:] = PALETTE["tree"]
    img[BOX] = PALETTE["building"]
    truth = np.zeros((H, W), bool)
    truth[BOX] = True
    return np.round(img * 255).astype(np.uint8), truth


def _away_from_edges(truth: np.ndarray) -> np.ndarray:
    import cv2

    k = np.ones((2 * BAND + 1, 2 * BAND + 1), np.uint8)
    t = truth.astype(np.uint8)
    return (cv2.erode(t, k) == t) & (cv2.dilate(t, k) == t)


class NearestColour(nn.Module):
    """SegFormer's convention: ImageNet-normalised [N,3,h,w] in, logits [N,C,h/4,w/4] out. A class's logit is
    20 * (mu_c . rgb - |mu_c|^2 / 2) of the 4x4-averaged raw colour: the nearest palette colour wins, so the
    winner is right only if the pixels were normalised as SegFormer's are."""

    def __init__(self, colours: list[tuple[float, float, float]], mean=MEAN, std=STD):
        super().__init__()
        mu = torch.tensor(colours, dtype=torch.float32)
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))
        self.head = nn.Conv2d(3, len(colours), 1)
        with torch.no_grad():
            self.head.weight.copy_(20 * mu.view(len(colours), 3, 1, 1))
            self.head.bias.copy_(-10 * (mu**2).sum(1))

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        rgb = nn.functional.avg_pool2d(pixel_values, 4) * self.std + self.mean
        return self.head(rgb)


def _semantic(export, tmp_path: Path, **kw):
    return export.export_semantic(
        NearestColour(list(PALETTE.values())), tmp_path / "seg.onnx", list(PALETTE), (64, 64), **kw
    )


def test_a_segformer_style_export_gives_m0_exactly_where_the_building_class_wins(export, tmp_path):
    res = _semantic(export, tmp_path)
    cfg_text = export.semantic_config(res)
    cfg = PriorsConfig.model_validate(
        yaml.safe_load(cfg_text)["priors"]
    )  # the printed lines are valid config
    assert cfg.segmenter == "onnx" and Path(cfg.segmentation_model) == res.model.resolve()
    assert "kept in M0 (1): building" in cfg_text
    seg = build_segmenter("onnx", SegmenterInputs(cfg))  # as the pipeline builds it
    img, truth = _photo()
    m0 = seg.segment(img, "view.png")
    assert m0.shape == truth.shape and m0.dtype == bool
    away = _away_from_edges(truth)
    assert away.mean() > 0.6
    assert np.array_equal(m0[away], truth[away])
    assert abs(int(m0.sum()) - int(truth.sum())) <= 2 * BAND * (48 + 56) // 2  # edges within half a cell

    # the same model fed raw [0,1] pixels (a broken normalisation contract) calls the sky building
    wrong = build_segmenter(
        "onnx",
        SegmenterInputs(
            cfg.model_copy(update={"segmentation_mean": [0, 0, 0], "segmentation_std": [1, 1, 1]})
        ),
    )
    assert not np.array_equal(wrong.segment(img, "view.png")[away], truth[away])


def test_the_model_normalisation_is_baked_into_the_graph(export, tmp_path):
    # a model trained on pixels scaled to [-1, 1] (mean = std = 0.5) still takes the pipeline's ImageNet ones
    half_mean, half_std = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)
    net = NearestColour(list(PALETTE.values()), half_mean, half_std)
    res = export.export_semantic(
        net, tmp_path / "halfnorm.onnx", list(PALETTE), (64, 64), model_mean=half_mean, model_std=half_std
    )
    cfg = PriorsConfig.model_validate(yaml.safe_load(export.semantic_config(res))["priors"])
    img, truth = _photo()
    m0 = build_segmenter("onnx", SegmenterInputs(cfg)).segment(img, "view.png")
    away = _away_from_edges(truth)
    assert np.array_equal(m0[away], truth[away])


class ColourPrompt(nn.Module):
    """CLIPSeg's convention: pixels [P,3,h,w] and one embedding per prompt [P,D] -> logits [P,h,w]. The embedding
    is a colour; the logit is positive where the pixel's raw colour lies within 0.15 of it."""

    def forward(self, pixel_values: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        rgb = pixel_values * torch.tensor(STD, dtype=torch.float32).view(1, 3, 1, 1)
        rgb = rgb + torch.tensor(MEAN, dtype=torch.float32).view(1, 3, 1, 1)
        d = (rgb - cond[:, :, None, None]).abs().amax(dim=1)
        return 40 * (0.15 - d)


def test_a_clipseg_style_export_fits_the_prompt_contract(export, tmp_path):
    prompts = ["sky", "tree", "building", "car"]
    colours = [PALETTE["sky"], PALETTE["tree"], PALETTE["building"], (0.9, 0.1, 0.1)]
    res = export.export_prompt(ColourPrompt(), torch.tensor(colours), prompts, tmp_path, "cs", (64, 64))
    cfg_text = export.prompt_config(res)
    cfg = PriorsConfig.model_validate(
        {**yaml.safe_load(cfg_text)["priors"], "background_classes": ["sky", "tree", "car"]}
    )
    seg = build_segmenter("onnx_prompt", SegmenterInputs(cfg))
    img, truth = _photo()
    away = _away_from_edges(truth)
    m0 = seg.segment(img, "view.png")  # the complement of the sky and tree masks (no red car: score < 0.5)
    assert np.array_equal(m0[away], truth[away])
    inst = seg.inst.instances(img, ["building", "car"])
    assert len(inst) == 1 and np.array_equal(inst[0][away], truth[away])


def test_without_transformers_the_script_says_what_to_install(export, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "transformers", None)  # import transformers raises ImportError
    assert export.main(["--segformer", "nvidia/segformer-b0-finetuned-ade-512-512", "--out", "unused"]) == 1
    assert "pip install transformers" in capsys.readouterr().err


def test_hugging_face_segformer_and_clipseg_export_as_transformers_runs_them(export, tmp_path):
    """Tiny random SegFormer and CLIPSeg built locally (no hub, no weights): the exported files give the logits
    transformers gives, CLIPSeg's from the tokenised prompts. Skipped where transformers is not installed."""
    tf = pytest.importorskip("transformers")
    from bim_align.priors.models import open_session, to_nchw

    rng = np.random.default_rng(0)
    img = (rng.random((45, 60, 3)) * 255).astype(np.uint8)
    names = ["wall", "building", "sky", "tree", "car"]
    torch.manual_seed(0)
    seg_cfg = tf.SegformerConfig(
        depths=[1, 1, 1, 1],
        hidden_sizes=[8, 8, 8, 8],
        num_attention_heads=[1, 1, 1, 1],
        decoder_hidden_size=8,
        num_labels=len(names),
        id2label=dict(enumerate(names)),
        label2id={n: i for i, n in enumerate(names)},
    )
    tf.SegformerForSemanticSegmentation(seg_cfg).save_pretrained(tmp_path / "segformer")
    tf.SegformerImageProcessor(size={"height": 64, "width": 64}).save_pretrained(tmp_path / "segformer")
    assert (
        export.main(["--segformer", str(tmp_path / "segformer"), "--out", str(tmp_path), "--name", "sf"]) == 0
    )
    net, _, mean, std, hw = export.load_segformer(str(tmp_path / "segformer"))
    assert hw == (64, 64)
    seg = OnnxSemanticSegmenter(tmp_path / "sf.onnx", tmp_path / "sf.classes.json", ["sky", "tree", "car"])
    x = to_nchw(img, hw, mean, std)
    with torch.no_grad():
        ref = net(pixel_values=torch.from_numpy(x)).logits[0].numpy()
    assert np.allclose(seg.logits(img), ref, atol=1e-5 + 1e-4 * np.abs(ref).max())

    letters = "abcdefghijklmnopqrstuvwxyz"
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1, **{c: 2 + i for i, c in enumerate(letters)}}
    vocab.update({c + "</w>": 28 + i for i, c in enumerate(letters)})
    (tmp_path / "vocab.json").write_text(json.dumps(vocab))
    (tmp_path / "merges.txt").write_text("#version: 0.2\n")
    tok = tf.CLIPTokenizer(str(tmp_path / "vocab.json"), str(tmp_path / "merges.txt"))
    text = tf.CLIPSegTextConfig(
        vocab_size=len(vocab),
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=1,
        num_attention_heads=2,
        max_position_embeddings=16,
        bos_token_id=0,
        eos_token_id=1,
        pad_token_id=1,
    )
    vision = tf.CLIPSegVisionConfig(
        hidden_size=16,
        intermediate_size=32,
        num_hidden_layers=3,
        num_attention_heads=2,
        image_size=64,
        patch_size=16,
    )
    cs_cfg = tf.CLIPSegConfig(
        text_config=text.to_dict(),
        vision_config=vision.to_dict(),
        projection_dim=8,
        extract_layers=[1, 2],
        reduce_dim=8,
        decoder_num_attention_heads=2,
        decoder_intermediate_size=16,
    )
    cs = tf.CLIPSegForImageSegmentation(cs_cfg).eval()
    cs.save_pretrained(tmp_path / "clipseg")
    clip_mean, clip_std = [0.48145466, 0.4578275, 0.40821073], [0.26862954, 0.26130258, 0.27577711]
    proc = tf.ViTImageProcessor(size={"height": 64, "width": 64}, image_mean=clip_mean, image_std=clip_std)
    tf.CLIPSegProcessor(image_processor=proc, tokenizer=tok).save_pretrained(tmp_path / "clipseg")
    prompts = ["sky", "tree", "building", "car"]
    args = [
        "--clipseg",
        str(tmp_path / "clipseg"),
        "--out",
        str(tmp_path),
        "--name",
        "cs",
        "--prompts",
        *prompts,
    ]
    assert export.main(args) == 0
    enc = open_session(tmp_path / "cs.encoder.onnx").run(None, {"image": to_nchw(img, (64, 64), MEAN, STD)})[
        0
    ]
    masks, scores = open_session(tmp_path / "cs.decoder.onnx").run(
        None, {"pixel_values": enc, "prompt_ids": np.array([0, 1, 3], np.int64)}
    )
    t = tok(["sky", "tree", "car"], padding=True, return_tensors="pt")
    raw = to_nchw(img, (64, 64), [0.0] * 3, [1.0] * 3)  # resized as the pipeline does, in [0, 1]
    clip = (raw - np.reshape(clip_mean, (1, 3, 1, 1))) / np.reshape(clip_std, (1, 3, 1, 1))
    x = torch.tensor(
        clip.repeat(3, 0), dtype=torch.float32
    )  # CLIPSeg's own normalisation, one image per prompt
    with torch.no_grad():
        ref = cs(input_ids=t["input_ids"], attention_mask=t["attention_mask"], pixel_values=x).logits.numpy()
    assert masks.shape == (3, 1, 64, 64) and scores.shape == (3, 1)
    assert np.allclose(masks[:, 0], ref, atol=1e-4 * max(1.0, np.abs(ref).max()))
