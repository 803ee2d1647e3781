#!/usr/bin/env python3
"""Export a learned segmenter to the ONNX contracts of the M0 stage, and print the config lines to use it.

Run it where the weights are (it needs ``pip install transformers`` for the Hugging Face models; the pipeline
itself never does):

    python3 scripts/export_segmenter.py --segformer nvidia/segformer-b0-finetuned-ade-512-512 --out models/
    python3 scripts/export_segmenter.py --clipseg CIDAS/clipseg-rd64-refined --out models/

``--segformer`` writes ``<out>/<name>.onnx`` and ``<out>/<name>.classes.json`` for ``priors.segmenter: onnx``
(``OnnxSemanticSegmenter``): one input float32 [1,3,h,w], RGB in [0,1] normalised with ``priors.segmentation_mean``
/ ``segmentation_std`` (ImageNet by default), static h, w (the size the model was trained at); first output
``logits`` [1,C,h',w'] (SegFormer: h/4, w/4). The class map is the model's ``id2label``; M0 is the complement of
the classes that match ``priors.background_classes`` (ADE20K's building, house and skyscraper are not background,
so they stay in M0).

``--clipseg`` writes ``<out>/<name>.encoder.onnx``, ``.decoder.onnx`` and ``.vocabulary.json`` for
``priors.segmenter: onnx_prompt`` and ``priors.instance_segmenter: onnx`` (``OnnxPromptSegmenter``, contract in
``bim_align/priors/instances.py``): the encoder takes ``image`` [1,3,h,w] (normalised as above) and outputs
``pixel_values`` (the image re-normalised for the model); the decoder takes ``pixel_values`` and ``prompt_ids``
int64 [P] (indices into the vocabulary, whose text embeddings are baked in at export) and outputs ``masks``
[P,1,h',w'] (logits, > 0 inside) and ``scores`` [P,1] (the sigmoid of the mask's largest logit). CLIPSeg gives one
semantic mask per prompt, not instances, so Q = 1; the whole model runs in the decoder, once per prompt list.

Either way the export bakes the model's own normalisation into the graph when it differs from the pipeline's
(``--pipeline-mean``/``--pipeline-std``, ImageNet by default), checks the file with the project's own signature
checks and compares onnxruntime's output with torch's on a random image.

The functions take a ``torch.nn.Module`` so they are tested without transformers (tests/test_export_segmenter.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
OPSET = 17


class ExportError(RuntimeError):
    """The model cannot be loaded or its export does not meet the contract."""


class Renormalise(nn.Module):
    """Pixels normalised with the pipeline's mean/std -> normalised with the model's own (identity when equal)."""

    def __init__(
        self,
        from_mean: Sequence[float],
        from_std: Sequence[float],
        to_mean: Sequence[float],
        to_std: Sequence[float],
    ):
        super().__init__()
        fm, fs = torch.tensor(from_mean).view(1, 3, 1, 1), torch.tensor(from_std).view(1, 3, 1, 1)
        tm, ts = torch.tensor(to_mean).view(1, 3, 1, 1), torch.tensor(to_std).view(1, 3, 1, 1)
        # x_model = (x * fs + fm - tm) / ts = x * a + b
        self.register_buffer("a", fs / ts)
        self.register_buffer("b", (fm - tm) / ts)
        self.identity = bool(torch.allclose(fm, tm) and torch.allclose(fs, ts))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x if self.identity else x * self.a + self.b


class _SemanticGraph(nn.Module):
    def __init__(self, model: nn.Module, renorm: Renormalise):
        super().__init__()
        self.model, self.renorm = model, renorm

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.model(self.renorm(x))
        return _logits(out)


def _logits(out: object) -> torch.Tensor:
    """A tensor, a Hugging Face output with ``.logits``, or a tuple whose first item is the logits."""
    if isinstance(out, torch.Tensor):
        return out
    lg = getattr(out, "logits", None)
    if isinstance(lg, torch.Tensor):
        return lg
    if isinstance(out, (tuple, list)) and out and isinstance(out[0], torch.Tensor):
        return out[0]
    raise ExportError(f"the model returned {type(out).__name__}, not logits")


@dataclass(frozen=True)
class SemanticExport:
    model: Path
    classes: Path
    class_names: dict[int, str]
    size: tuple[int, int]
    pipeline_mean: tuple[float, ...] = IMAGENET_MEAN
    pipeline_std: tuple[float, ...] = IMAGENET_STD


@dataclass(frozen=True)
class PromptExport:
    encoder: Path
    decoder: Path
    vocabulary: Path
    prompts: list[str] = field(default_factory=list)
    size: tuple[int, int] = (352, 352)
    pipeline_mean: tuple[float, ...] = IMAGENET_MEAN
    pipeline_std: tuple[float, ...] = IMAGENET_STD


def _export(module: nn.Module, args: tuple, path: Path, inputs: list[str], outputs: list[str], axes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    module.eval()
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation and tracer warnings
        # dynamo=False: the TorchScript exporter needs no onnxscript and handles SegFormer/CLIPSeg as they are
        torch.onnx.export(
            module,
            args,
            str(path),
            input_names=inputs,
            output_names=outputs,
            dynamic_axes=axes,
            opset_version=OPSET,
            dynamo=False,
        )


def _compare(session_out: np.ndarray, torch_out: torch.Tensor, what: str) -> None:
    ref = torch_out.detach().cpu().numpy()
    if session_out.shape != ref.shape:
        raise ExportError(f"{what}: onnxruntime gives shape {session_out.shape}, torch {ref.shape}")
    tol = 1e-3 * max(1.0, float(np.abs(ref).max()))
    err = float(np.abs(session_out - ref).max())
    if err > tol:
        raise ExportError(f"{what}: onnxruntime differs from torch by {err:.3g} (tolerance {tol:.3g})")


def export_semantic(
    model: nn.Module,
    out: str | Path,
    class_names: dict[int, str] | Sequence[str],
    size: tuple[int, int] = (512, 512),
    *,
    model_mean: Sequence[float] = IMAGENET_MEAN,
    model_std: Sequence[float] = IMAGENET_STD,
    pipeline_mean: Sequence[float] = IMAGENET_MEAN,
    pipeline_std: Sequence[float] = IMAGENET_STD,
    check: bool = True,
) -> SemanticExport:
    """Export a semantic segmenter (input [1,3,h,w] -> logits [1,C,h',w']) for ``priors.segmenter: onnx``.

    ``model`` sees pixels normalised with ``model_mean``/``model_std``; the exported graph takes them normalised
    with the pipeline's ``pipeline_mean``/``pipeline_std`` (``priors.segmentation_mean``/``_std``) at the static
    size ``size`` (h, w). ``out`` is the .onnx path; the class map is written beside it as ``<stem>.classes.json``.
    """
    from bim_align.priors.models import open_session, read_signature, require_ranks

    path = Path(out)
    names = dict(class_names) if isinstance(class_names, dict) else dict(enumerate(class_names))
    names = {int(k): str(v) for k, v in names.items()}
    graph = _SemanticGraph(model, Renormalise(pipeline_mean, pipeline_std, model_mean, model_std)).eval()
    x = torch.randn(1, 3, int(size[0]), int(size[1]), generator=torch.Generator().manual_seed(0))
    _export(graph, (x,), path, ["pixel_values"], ["logits"], None)
    classes = path.with_name(f"{path.stem}.classes.json")
    classes.write_text(json.dumps([names.get(i, f"class {i}") for i in range(max(names) + 1)], indent=1))
    sig = read_signature(path, "segmentation")
    require_ranks(sig, "segmentation", first_input=(4,), first_output=(4,))
    c = sig.outputs[0].shape[1]
    if isinstance(c, int) and c != max(names) + 1:
        raise ExportError(f"{path}: the model outputs {c} classes but its class map has {max(names) + 1}")
    if check:
        with torch.no_grad():
            ref = graph(x)
        got = open_session(path).run(None, {sig.inputs[0].name: x.numpy()})[0]
        _compare(got, ref, f"{path}")
    return SemanticExport(
        path, classes, names, (int(size[0]), int(size[1])), tuple(pipeline_mean), tuple(pipeline_std)
    )


class _PromptEncoder(nn.Module):
    def __init__(self, renorm: Renormalise):
        super().__init__()
        self.renorm = renorm

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.renorm(image) + 0.0  # + 0: the output is a node of its own, not the graph input


class _PromptDecoder(nn.Module):
    def __init__(self, model: nn.Module, embeddings: torch.Tensor):
        super().__init__()
        self.model = model
        self.register_buffer("embeddings", embeddings.detach().float())

    def forward(
        self, pixel_values: torch.Tensor, prompt_ids: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        p = prompt_ids.shape[0]
        cond = self.embeddings[prompt_ids]
        lg = _logits(self.model(pixel_values.expand(p, -1, -1, -1), cond))
        masks = lg.reshape(p, 1, lg.shape[-2], lg.shape[-1])
        scores = torch.sigmoid(masks.amax(dim=(2, 3)))
        return masks, scores


def export_prompt(
    model: nn.Module,
    embeddings: torch.Tensor,
    prompts: Sequence[str],
    out_dir: str | Path,
    name: str = "prompt",
    size: tuple[int, int] = (352, 352),
    *,
    model_mean: Sequence[float] = IMAGENET_MEAN,
    model_std: Sequence[float] = IMAGENET_STD,
    pipeline_mean: Sequence[float] = IMAGENET_MEAN,
    pipeline_std: Sequence[float] = IMAGENET_STD,
    check: bool = True,
) -> PromptExport:
    """Export a text-conditioned segmenter as the encoder/decoder pair ``OnnxPromptSegmenter`` expects.

    ``model(pixel_values [P,3,h,w], embeddings [P,D]) -> logits [P,h',w']`` (or [P,1,h',w'], or an output with
    ``.logits``), CLIPSeg's ``conditional_embeddings`` convention; ``embeddings`` [V,D] are the text embeddings of
    ``prompts`` (the vocabulary, in id order), computed at export so onnxruntime needs no tokenizer.
    """
    from bim_align.priors.instances import check_prompt_models
    from bim_align.priors.models import open_session

    prompts = list(prompts)
    if embeddings.ndim != 2 or embeddings.shape[0] != len(prompts):
        raise ExportError(f"embeddings {tuple(embeddings.shape)} must be [{len(prompts)}, D], one per prompt")
    root = Path(out_dir)
    enc_path, dec_path = root / f"{name}.encoder.onnx", root / f"{name}.decoder.onnx"
    vocab = root / f"{name}.vocabulary.json"
    enc = _PromptEncoder(Renormalise(pipeline_mean, pipeline_std, model_mean, model_std)).eval()
    dec = _PromptDecoder(model, embeddings).eval()
    x = torch.randn(1, 3, int(size[0]), int(size[1]), generator=torch.Generator().manual_seed(0))
    ids = torch.arange(min(2, len(prompts)), dtype=torch.int64)
    _export(enc, (x,), enc_path, ["image"], ["pixel_values"], None)
    with torch.no_grad():
        px = enc(x)
    axes = {"prompt_ids": {0: "P"}, "masks": {0: "P"}, "scores": {0: "P"}}
    _export(dec, (px, ids), dec_path, ["pixel_values", "prompt_ids"], ["masks", "scores"], axes)
    vocab.write_text(json.dumps(prompts, indent=1))
    check_prompt_models(enc_path, dec_path)
    if check:
        got_px = open_session(enc_path).run(None, {"image": x.numpy()})[0]
        _compare(got_px, px, f"{enc_path}")
        one = ids[-1:]  # another prompt count than the traced one: P must not be baked into the graph
        with torch.no_grad():
            ref_m, ref_s = dec(px, one)
        got_m, got_s = open_session(dec_path).run(None, {"pixel_values": got_px, "prompt_ids": one.numpy()})
        _compare(got_m, ref_m, f"{dec_path} masks")
        _compare(got_s, ref_s, f"{dec_path} scores")
    return PromptExport(
        enc_path,
        dec_path,
        vocab,
        prompts,
        (int(size[0]), int(size[1])),
        tuple(pipeline_mean),
        tuple(pipeline_std),
    )


# --- config lines ---------------------------------------------------------------------------------


def _floats(v: Sequence[float]) -> str:
    return "[" + ", ".join(f"{float(x):g}" for x in v) + "]"


def semantic_config(result: SemanticExport, background: Sequence[str] | None = None) -> str:
    """The ``priors`` lines of a run config that select the exported model (YAML), with what counts as background."""
    from bim_align.priors.config import PAPER_BACKGROUND_PROMPTS
    from bim_align.priors.segmentation import background_ids

    bg_prompts = list(background) if background is not None else list(PAPER_BACKGROUND_PROMPTS)
    bg = background_ids(result.class_names, bg_prompts)
    kept = [n for i, n in sorted(result.class_names.items()) if i not in bg]
    lines = [
        "priors:",
        "  segmenter: onnx",
        f"  segmentation_model: {json.dumps(str(result.model.resolve()))}",
        f"  segmentation_classes: {json.dumps(str(result.classes.resolve()))}",
        f"  segmentation_mean: {_floats(result.pipeline_mean)}",
        f"  segmentation_std: {_floats(result.pipeline_std)}",
    ]
    if background is not None:
        lines.append(f"  background_classes: {json.dumps(bg_prompts)}")
    lines += [
        f"# {len(bg)} of {len(result.class_names)} classes are background (M0 is their complement): "
        + ", ".join(f"{i} {result.class_names[i]}" for i in sorted(bg)[:30])
        + (" ..." if len(bg) > 30 else ""),
        f"# kept in M0 ({len(kept)}): " + ", ".join(kept[:30]) + (" ..." if len(kept) > 30 else ""),
    ]
    if not bg:
        lines.append("# WARNING: no class matches priors.background_classes: the run will refuse this model")
    return "\n".join(lines)


def prompt_config(result: PromptExport, m0: bool = True) -> str:
    """The ``priors`` lines that select the exported prompt pair, for M0 (``onnx_prompt``) and M2's instances."""
    lines = ["priors:"]
    if m0:
        lines.append("  segmenter: onnx_prompt")
    lines += [
        "  instance_segmenter: onnx",
        f"  instance_encoder: {json.dumps(str(result.encoder.resolve()))}",
        f"  instance_decoder: {json.dumps(str(result.decoder.resolve()))}",
        f"  instance_vocabulary: {json.dumps(str(result.vocabulary.resolve()))}",
        f"  segmentation_mean: {_floats(result.pipeline_mean)}",
        f"  segmentation_std: {_floats(result.pipeline_std)}",
        f"# vocabulary ({len(result.prompts)}): " + ", ".join(result.prompts),
    ]
    return "\n".join(lines)


# --- Hugging Face loaders (transformers only here, imported lazily) ----------------------------------


def _transformers():
    try:
        import transformers
    except ImportError as e:
        raise ExportError(
            "exporting a Hugging Face model needs transformers, which BIM-Align does not install: "
            "pip install transformers"
        ) from e
    return transformers


def _processor_norm(proc: object, fallback: tuple[Sequence[float], Sequence[float]]):
    ip = getattr(proc, "image_processor", proc)
    mean, std = getattr(ip, "image_mean", None), getattr(ip, "image_std", None)
    if mean is None or std is None:
        return fallback
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


def _processor_hw(proc: object, fallback: tuple[int, int]) -> tuple[int, int]:
    """(h, w) an image processor resizes to: its ``size`` (a dict or, in newer transformers, an object)."""
    size = getattr(getattr(proc, "image_processor", proc), "size", None)

    def get(key: str) -> int | None:
        v = size.get(key) if isinstance(size, dict) else getattr(size, key, None)
        return int(v) if isinstance(v, (int, float)) and v > 0 else None

    h, w, edge = get("height"), get("width"), get("shortest_edge")
    if h and w:
        return h, w
    return (edge, edge) if edge else fallback


def load_segformer(model_id: str) -> tuple[nn.Module, dict[int, str], tuple, tuple, tuple[int, int]]:
    """(module, id2label, mean, std, (h, w)) of a Hugging Face SegFormer (a hub id or a local folder)."""
    tf = _transformers()
    net = tf.SegformerForSemanticSegmentation.from_pretrained(model_id).eval()
    names = {int(k): str(v) for k, v in net.config.id2label.items()}
    mean, std, hw = IMAGENET_MEAN, IMAGENET_STD, (512, 512)
    try:
        proc = tf.AutoImageProcessor.from_pretrained(model_id)
        mean, std = _processor_norm(proc, (mean, std))
        hw = _processor_hw(proc, hw)
    except (OSError, ValueError):  # no preprocessor_config.json: SegFormer's published defaults
        pass
    return net, names, mean, std, hw


class _ClipSegLogits(nn.Module):
    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, pixel_values: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.net(pixel_values=pixel_values, conditional_embeddings=cond).logits


def load_clipseg(
    model_id: str, prompts: Sequence[str]
) -> tuple[nn.Module, torch.Tensor, tuple, tuple, tuple]:
    """(module, text embeddings [V,D], mean, std, (h, w)) of a Hugging Face CLIPSeg and the prompts."""
    tf = _transformers()
    net = tf.CLIPSegForImageSegmentation.from_pretrained(model_id).eval()
    proc = tf.CLIPSegProcessor.from_pretrained(model_id)
    tok = proc.tokenizer(list(prompts), padding=True, return_tensors="pt")
    with torch.no_grad():
        emb = net.get_conditional_embeddings(
            batch_size=len(prompts), input_ids=tok["input_ids"], attention_mask=tok["attention_mask"]
        )
    if not isinstance(emb, torch.Tensor):  # an output object in some transformers versions
        emb = emb.pooler_output
    mean, std = _processor_norm(
        proc, ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711))
    )
    return _ClipSegLogits(net), emb, mean, std, _processor_hw(proc, (352, 352))


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--segformer", metavar="MODEL_ID_OR_DIR", help="a Hugging Face SegFormer (priors.segmenter: onnx)"
    )
    src.add_argument("--clipseg", metavar="MODEL_ID_OR_DIR", help="a Hugging Face CLIPSeg (onnx_prompt)")
    ap.add_argument("--out", default="models", help="output folder (default: models)")
    ap.add_argument("--name", help="file stem (default: the model's folder or id)")
    ap.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), help="input size (default: the model's)")
    ap.add_argument("--prompts", nargs="+", help="CLIPSeg vocabulary (default: priors.instance_prompts)")
    ap.add_argument(
        "--background", nargs="+", help="priors.background_classes to print (default: the paper's)"
    )
    ap.add_argument(
        "--pipeline-mean",
        type=float,
        nargs=3,
        metavar=("R", "G", "B"),
        default=list(IMAGENET_MEAN),
        help="priors.segmentation_mean the run will use (default: ImageNet, the config default)",
    )
    ap.add_argument(
        "--pipeline-std",
        type=float,
        nargs=3,
        metavar=("R", "G", "B"),
        default=list(IMAGENET_STD),
        help="priors.segmentation_std the run will use (default: ImageNet)",
    )
    ap.add_argument("--no-check", action="store_true", help="skip the onnxruntime-against-torch comparison")
    a = ap.parse_args(argv)
    model_id = a.segformer or a.clipseg
    name = a.name or Path(model_id.rstrip("/")).name
    norm = {"pipeline_mean": a.pipeline_mean, "pipeline_std": a.pipeline_std, "check": not a.no_check}
    try:
        if a.segformer:
            net, names, mean, std, hw = load_segformer(model_id)
            res = export_semantic(
                net,
                Path(a.out) / f"{name}.onnx",
                names,
                tuple(a.size or hw),
                model_mean=mean,
                model_std=std,
                **norm,
            )
            print(f"wrote {res.model} and {res.classes}; paste into the run config:\n")
            print(semantic_config(res, a.background))
        else:
            from bim_align.priors.config import PriorsConfig

            prompts = a.prompts or PriorsConfig().instance_prompts
            net, emb, mean, std, hw = load_clipseg(model_id, prompts)
            pres = export_prompt(
                net, emb, prompts, a.out, name, tuple(a.size or hw), model_mean=mean, model_std=std, **norm
            )
            print(f"wrote {pres.encoder}, {pres.decoder} and {pres.vocabulary}; paste into the run config:\n")
            print(prompt_config(pres))
    except ExportError as e:
        print(f"export_segmenter: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing
    sys.exit(main())
