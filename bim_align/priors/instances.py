"""Instance masks (paper section 2.5): text prompts in, instance masks out.

``InstanceSegmenter`` is the SAM3-style interface used for M2's instance masks (and, through
``segmentation.PromptBackgroundSegmenter``, for M0 from the background prompts).

``OnnxPromptSegmenter`` runs a user-supplied encoder/decoder pair. Expected I/O:

- encoder: input ``image`` float32 [1,3,H,W], RGB in [0,1] normalised with ``mean``/``std``,
  resized to the static H, W of the model (or ``input_size`` when dynamic). Its outputs (any
  names, e.g. ``image_embeddings`` [1,D,h,w]) are all handed to the decoder under the same names.
- decoder: the encoder's outputs plus ``prompt_ids`` int64 [P]: indices of the text prompts in the
  vocabulary JSON (a list of the prompts whose text embeddings were baked into the export, in id
  order; text encoding is done at export time so onnxruntime needs no tokenizer). Outputs
  ``masks`` float32 [P,Q,h',w'] (logits, > 0 inside) and ``scores`` float32 [P,Q] (in [0,1]) for
  Q instance queries per prompt.

``SuperpixelInstances`` needs no weights: Felzenszwalb's graph-based segments (scikit-image) with a
scale relative to the image size stand in for the instances; prompts are ignored.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from bim_align.errors import InputError
from bim_align.priors.models import (
    load_names,
    open_session,
    read_signature,
    require_ranks,
    static_hw,
    to_nchw,
)
from bim_align.priors.segmentation import BACKGROUND_SYNONYMS, _tokens


@runtime_checkable
class InstanceSegmenter(Protocol):
    name: str

    def instances(self, image_rgb: np.ndarray, prompts: list[str]) -> list[np.ndarray]:
        """``image_rgb`` uint8 HxWx3 -> instance masks, each bool HxW."""
        ...


ENCODER_INPUT = "image"
DECODER_PROMPT_INPUT = "prompt_ids"
DECODER_MASKS = "masks"
DECODER_SCORES = "scores"


def check_prompt_models(encoder: str | Path, decoder: str | Path):
    """Signatures of an encoder/decoder pair, checked against the documented I/O (``InputError`` otherwise)."""
    enc = read_signature(encoder, "instance encoder")
    dec = read_signature(decoder, "instance decoder")
    require_ranks(enc, "instance encoder", inputs={ENCODER_INPUT: (4,)})
    require_ranks(
        dec,
        "instance decoder",
        inputs={DECODER_PROMPT_INPUT: (1,)},
        outputs={DECODER_MASKS: (4,), DECODER_SCORES: (2,)},
    )
    enc_out = {o.name for o in enc.outputs}
    missing = [i.name for i in dec.inputs if i.name != DECODER_PROMPT_INPUT and i.name not in enc_out]
    if missing:
        raise InputError(
            f"instance decoder {decoder} needs inputs {missing} that encoder {encoder} does not output "
            f"(it outputs {sorted(enc_out)}): give a matching encoder/decoder pair"
        )
    return enc, dec


class OnnxPromptSegmenter:
    """Prompt-based instance segmentation from an ONNX encoder/decoder pair (I/O in the module docstring)."""

    def __init__(
        self,
        encoder_path: str | Path,
        decoder_path: str | Path,
        vocabulary: str | Path | list[str],
        input_size: tuple[int, int] | list[int] = (1008, 1008),
        mean: list[float] = (0.485, 0.456, 0.406),
        std: list[float] = (0.229, 0.224, 0.225),
        score_threshold: float = 0.5,
        threads: int = 1,
    ):
        enc, dec = check_prompt_models(encoder_path, decoder_path)
        self.vocab = (
            list(vocabulary)
            if isinstance(vocabulary, list)
            else [v for _, v in sorted(load_names(vocabulary, "instance vocabulary").items())]
        )
        self.hw = static_hw(enc.input(ENCODER_INPUT), input_size)
        self.mean, self.std = list(mean), list(std)
        self.score_threshold = score_threshold
        self._enc = open_session(encoder_path, threads)
        self._dec = open_session(decoder_path, threads)
        self._dec_inputs = [i.name for i in dec.inputs]
        self.name = f"onnx_prompt:{Path(encoder_path).name}+{Path(decoder_path).name}"

    def prompt_ids(self, prompts: list[str]) -> list[int]:
        """Vocabulary ids of the prompts (exact name, else a synonym); prompts the export lacks are skipped."""
        ids: list[int] = []
        for p in prompts:
            words = {p.lower(), *(s.lower() for s in BACKGROUND_SYNONYMS.get(p.lower(), []))}
            for i, v in enumerate(self.vocab):
                if _tokens(v) & words and i not in ids:
                    ids.append(i)
        return ids

    def instances(self, image_rgb: np.ndarray, prompts: list[str]) -> list[np.ndarray]:
        ids = self.prompt_ids(prompts)
        if not ids:
            return []
        x = to_nchw(image_rgb, self.hw, self.mean, self.std)
        enc_names = [o.name for o in self._enc.get_outputs()]
        feats = dict(zip(enc_names, self._enc.run(None, {ENCODER_INPUT: x})))
        feed = {n: feats[n] for n in self._dec_inputs if n != DECODER_PROMPT_INPUT}
        feed[DECODER_PROMPT_INPUT] = np.asarray(ids, np.int64)
        out = dict(zip([o.name for o in self._dec.get_outputs()], self._dec.run(None, feed)))
        masks, scores = out[DECODER_MASKS], out[DECODER_SCORES]
        if masks.ndim != 4 or scores.shape != masks.shape[:2]:
            raise InputError(
                f"instance decoder returned masks {masks.shape} and scores {scores.shape}; "
                "expected [P,Q,h,w] and [P,Q]"
            )
        H, W = image_rgb.shape[:2]
        result: list[np.ndarray] = []
        for p, q in zip(*np.nonzero(scores >= self.score_threshold)):
            m = cv2.resize(masks[p, q].astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR) > 0
            if m.any():
                result.append(m)
        return result


class SuperpixelInstances:
    """No-weights instance proposals: Felzenszwalb superpixels, sized relative to the image."""

    def __init__(self, scale: float = 0.5, min_size_fraction: float = 0.001, sigma: float = 0.8):
        self.scale = scale
        self.min_size_fraction = min_size_fraction
        self.sigma = sigma
        self.name = f"superpixels:felzenszwalb(scale={scale},min={min_size_fraction})"

    def labels(self, image_rgb: np.ndarray) -> np.ndarray:
        from skimage.segmentation import felzenszwalb

        H, W = image_rgb.shape[:2]
        return felzenszwalb(
            image_rgb,
            scale=self.scale * float(np.hypot(H, W)),
            sigma=self.sigma,
            min_size=max(4, int(self.min_size_fraction * H * W)),
        )

    def instances(self, image_rgb: np.ndarray, prompts: list[str]) -> list[np.ndarray]:
        lab = self.labels(image_rgb)
        return [lab == i for i in range(int(lab.max()) + 1)]
