"""Inverse-depth priors (paper section 2.4): a monocular ONNX model, or the dense reconstruction.

``OnnxDepthModel`` runs a user-supplied monocular relative inverse-depth (disparity) model, for
example Depth Anything V2 exported to ONNX. I/O: one input float32 [1,3,h,w], RGB in [0,1]
normalised with ``mean``/``std`` (ImageNet by default), resized bilinearly to the model's static
size or to ``input_size`` (h, w; multiples of 14 for ViT patch models) when dynamic; first output
[1,1,h',w'] or [1,h',w']: inverse depth up to an unknown scale and shift (larger = nearer). The
prediction is resized bilinearly back to the image size; ``calibration.py`` fixes scale and shift.

The no-weights default reads the dense stage's per-view z-depth maps (``dense/depth/<stem>.npy``,
SfM units, 0 = invalid) and inverts them. Holes are left at 0 = invalid, not filled: the depth
loss is masked where the prior is 0, and a filled value would supervise depth nobody measured.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from bim_align.errors import InputError
from bim_align.priors.models import open_session, read_signature, require_ranks, static_hw, to_nchw


def check_depth_model(path: str | Path):
    sig = read_signature(path, "depth")
    require_ranks(sig, "depth", first_input=(4,), first_output=(3, 4))
    return sig


class OnnxDepthModel:
    """Relative inverse depth from an ONNX monocular model (I/O in the module docstring)."""

    def __init__(
        self,
        model_path: str | Path,
        input_size: tuple[int, int] | list[int] = (518, 518),
        mean: list[float] = (0.485, 0.456, 0.406),
        std: list[float] = (0.229, 0.224, 0.225),
        threads: int = 1,
    ):
        sig = check_depth_model(model_path)
        self.model_path = str(model_path)
        self.hw = static_hw(sig.inputs[0], input_size)
        self.mean, self.std = list(mean), list(std)
        self._session = open_session(model_path, threads)
        self._input = sig.inputs[0].name
        self.name = f"onnx_depth:{Path(model_path).name}"

    def predict(self, image_rgb: np.ndarray) -> np.ndarray:
        """Relative inverse depth float32 HxW at the image's size."""
        out = self._session.run(None, {self._input: to_nchw(image_rgb, self.hw, self.mean, self.std)})[0]
        out = np.asarray(out, np.float32)
        if out.ndim == 4 and out.shape[:2] == (1, 1):
            out = out[0, 0]
        elif out.ndim == 3 and out.shape[0] == 1:
            out = out[0]
        else:
            raise InputError(
                f"depth model {self.model_path} returned shape {out.shape}, expected [1,1,h,w] or [1,h,w]"
            )
        H, W = image_rgb.shape[:2]
        return cv2.resize(out, (W, H), interpolation=cv2.INTER_LINEAR)


def inverse_depth_from_z(depth: np.ndarray) -> np.ndarray:
    """z-depth (0, negative, inf or NaN = invalid) -> inverse depth float32 with 0 = invalid."""
    d = np.asarray(depth, np.float32)
    ok = np.isfinite(d) & (d > 0)
    inv = np.zeros_like(d)
    inv[ok] = 1.0 / d[ok]
    return inv


def read_dense_inverse_depth(path: str | Path, hw: tuple[int, int]) -> np.ndarray:
    """The dense stage's z-depth map of one view as inverse depth at ``hw`` (nearest resize: no mixing across edges)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"dense depth map {p} is missing: rerun the dense stage or choose priors.depth_source='onnx'"
        )
    from bim_align.reconstruct.dense import rescale_depth

    # the map may be stored at the dense stage's working size: rescaled with pixel centres kept
    return inverse_depth_from_z(rescale_depth(np.load(p), hw[1], hw[0]))
