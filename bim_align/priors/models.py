"""User-supplied ONNX models: validation before any long stage, sessions, preprocessing.

Every model here is optional and user supplied (no registry ships the weights). ``check_onnx``
reads only the graph's signature, so a wrong or corrupt file fails in milliseconds with an
``InputError`` naming it, long before SfM has run.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bim_align.errors import InputError


@dataclass(frozen=True)
class TensorSig:
    name: str
    shape: tuple[int | str | None, ...]
    """Static sizes as ints, symbolic ones as their names (or None)."""
    elem_type: int

    @property
    def rank(self) -> int:
        return len(self.shape)


@dataclass(frozen=True)
class OnnxSignature:
    path: str
    inputs: list[TensorSig]
    outputs: list[TensorSig]

    def input(self, name: str) -> TensorSig | None:
        return next((t for t in self.inputs if t.name == name), None)

    def output(self, name: str) -> TensorSig | None:
        return next((t for t in self.outputs if t.name == name), None)


def _sig(value_info) -> TensorSig:
    tt = value_info.type.tensor_type
    dims: list[int | str | None] = []
    for d in tt.shape.dim:
        if d.HasField("dim_value"):
            dims.append(int(d.dim_value))
        elif d.HasField("dim_param"):
            dims.append(d.dim_param)
        else:
            dims.append(None)
    return TensorSig(value_info.name, tuple(dims), int(tt.elem_type))


def read_signature(path: str | Path, role: str) -> OnnxSignature:
    """Inputs and outputs of an ONNX file; ``InputError`` naming ``role`` and the file when unusable."""
    import onnx

    p = Path(path)
    if not p.is_file():
        raise InputError(
            f"{role} model {p} does not exist: give the path of an .onnx file or leave it unset "
            "to use the no-weights default"
        )
    try:
        model = onnx.load(str(p), load_external_data=False)
    except Exception as e:  # protobuf raises DecodeError and friends
        raise InputError(
            f"{role} model {p} is not an ONNX model ({type(e).__name__}: {e}); "
            "export it with torch.onnx.export or onnx.save"
        ) from e
    graph = model.graph
    if len(graph.output) == 0 or len(graph.node) == 0:
        raise InputError(f"{role} model {p} is not an ONNX model with a graph (no nodes or outputs)")
    init = {t.name for t in graph.initializer}
    inputs = [_sig(v) for v in graph.input if v.name not in init]
    outputs = [_sig(v) for v in graph.output]
    return OnnxSignature(str(p), inputs, outputs)


def require_ranks(
    sig: OnnxSignature,
    role: str,
    *,
    inputs: dict[str, tuple[int, ...]] | None = None,
    outputs: dict[str, tuple[int, ...]] | None = None,
    first_input: tuple[int, ...] | None = None,
    first_output: tuple[int, ...] | None = None,
) -> None:
    """Check tensor ranks by name (or of the first input/output); ``InputError`` naming the file otherwise."""

    def check(t: TensorSig | None, want: tuple[int, ...], what: str) -> None:
        if t is None:
            raise InputError(
                f"{role} model {sig.path} has no {what}; its inputs are "
                f"{[i.name for i in sig.inputs]} and outputs {[o.name for o in sig.outputs]}"
            )
        if t.rank not in want:
            raise InputError(
                f"{role} model {sig.path}: {what} '{t.name}' has rank {t.rank} (shape {list(t.shape)}), "
                f"expected rank {' or '.join(map(str, want))}"
            )

    if first_input is not None:
        check(sig.inputs[0] if sig.inputs else None, first_input, "input")
    if first_output is not None:
        check(sig.outputs[0] if sig.outputs else None, first_output, "output")
    for name, want in (inputs or {}).items():
        check(sig.input(name), want, f"input '{name}'")
    for name, want in (outputs or {}).items():
        check(sig.output(name), want, f"output '{name}'")


def open_session(path: str | Path, threads: int = 1):
    """An onnxruntime CPU session (one intra-op thread by default: the CPU is shared by views/workers)."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    providers = [
        p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in ort.get_available_providers()
    ]
    try:
        return ort.InferenceSession(str(path), sess_options=so, providers=providers)
    except Exception as e:
        raise InputError(f"onnxruntime cannot load {path}: {e}") from e


def static_hw(sig: TensorSig, fallback: tuple[int, int] | list[int]) -> tuple[int, int]:
    """(h, w) of an NCHW input when static, else ``fallback``."""
    h, w = sig.shape[2], sig.shape[3]
    if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0:
        return h, w
    return int(fallback[0]), int(fallback[1])


def to_nchw(image_rgb: np.ndarray, hw: tuple[int, int], mean, std) -> np.ndarray:
    """uint8 HxWx3 RGB -> float32 [1,3,h,w]: bilinear resize, scale to [0,1], (x - mean) / std."""
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"expected an HxWx3 RGB image, got shape {img.shape}")
    h, w = hw
    x = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA if h < img.shape[0] else cv2.INTER_LINEAR)
    x = (x.astype(np.float32) / 255.0 - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def load_names(path: str | Path, role: str) -> dict[int, str]:
    """A JSON list of names (index = id) or a map {id: name} -> {id: name}."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{role} file {p} does not exist: give a JSON list of names or a map {{id: name}}")
    try:
        data = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{role} file {p} is not JSON: {e}") from e
    if isinstance(data, dict) and "id2label" in data:  # a Hugging Face config.json works as it is
        data = data["id2label"]
    if isinstance(data, list) and all(isinstance(n, str) for n in data):
        return dict(enumerate(data))
    if isinstance(data, dict):
        try:
            return {int(k): str(v) for k, v in data.items()}
        except ValueError as e:
            raise InputError(f"{role} file {p}: keys of a name map must be integer ids ({e})") from e
    raise InputError(f"{role} file {p} must be a JSON list of names or a map {{id: name}}")
