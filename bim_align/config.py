"""The pipeline config: one documented sub-config per stage, named presets, YAML/JSON loading.

Each stage's config class and its preset overrides live beside the stage (``<pkg>/config.py``);
this module composes them. ``resolve_config`` is what the CLI and flows call; the resolved config
is saved into ``run.json`` so a run can be reproduced from its folder.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError

from bim_align.align import config as align_cfg
from bim_align.configbase import StageConfig, error_lines
from bim_align.errors import InputError
from bim_align.evaluate import config as eval_cfg
from bim_align.io import config as io_cfg
from bim_align.paper_method import paper_overrides
from bim_align.priors import config as priors_cfg
from bim_align.progress import config as progress_cfg
from bim_align.reconstruct import config as recon_cfg
from bim_align.scaleout import ServiceConfig
from bim_align.synthetic import config as synth_cfg


class ConfigError(InputError):
    """The config (preset, config file or overrides) is unusable; ``lines`` holds one message per
    problem, each ``<field path>: <what is wrong>``."""

    def __init__(self, lines: list[str]):
        self.lines = list(lines)
        super().__init__("\n".join(self.lines))


PRESET_NAMES: tuple[str, ...] = ("quick", "default", "paper")


class PipelineConfig(StageConfig):
    preset: str = "default"
    """Name of the preset this config started from."""
    seed: int = Field(0, ge=0)
    """Global seed; stage seeds derive from it."""
    device: Literal["auto", "cpu", "cuda"] = "auto"
    """Torch device for rendering and optimisation."""
    render_backend: Literal["auto", "torch", "gsplat"] = "auto"
    """Rasterizer backend: gsplat on CUDA, our torch rasterizer elsewhere."""
    synth: synth_cfg.SynthConfig = Field(default_factory=synth_cfg.SynthConfig)
    """Synthetic survey generator."""
    sfm: recon_cfg.SfmConfig = Field(default_factory=recon_cfg.SfmConfig)
    """Structure from motion."""
    dense: recon_cfg.DenseConfig = Field(default_factory=recon_cfg.DenseConfig)
    """Dense cloud."""
    building: recon_cfg.BuildingConfig = Field(default_factory=recon_cfg.BuildingConfig)
    """Building extraction."""
    bim: io_cfg.BimConfig = Field(default_factory=io_cfg.BimConfig)
    """BIM loading and filtering."""
    init: align_cfg.InitConfig = Field(default_factory=align_cfg.InitConfig)
    """Initial alignment."""
    icp: align_cfg.IcpConfig = Field(default_factory=align_cfg.IcpConfig)
    """ICP-with-scale peer."""
    coarse: align_cfg.TrainConfig = Field(default_factory=align_cfg.TrainConfig)
    """Coarse 3DGS alignment."""
    fine: align_cfg.TrainConfig = Field(default_factory=lambda: align_cfg.TrainConfig(mask="M3"))
    """Fine 3DGS alignment."""
    priors: priors_cfg.PriorsConfig = Field(default_factory=priors_cfg.PriorsConfig)
    """Masks and depth."""
    evaluate: eval_cfg.EvaluateConfig = Field(default_factory=eval_cfg.EvaluateConfig)
    """Overlays and reports."""
    inputs: io_cfg.InputConfig = Field(default_factory=io_cfg.InputConfig)
    """Limits the inputs are checked against before any stage runs (``bim_align.preflight``)."""
    progress: progress_cfg.ProgressConfig = Field(default_factory=progress_cfg.ProgressConfig)
    """Per-element progress and deviations under the final alignment (``progress/``, ``bim_frame/``)."""
    service: ServiceConfig = Field(default_factory=ServiceConfig)
    """Task runner and batching of the per-image stages (``bim_align.scaleout``, docs/SCALING.md)."""


_STAGE_PRESETS = (
    recon_cfg.PRESETS,
    align_cfg.PRESETS,
    priors_cfg.PRESETS,
    synth_cfg.PRESETS,
    eval_cfg.PRESETS,
    io_cfg.PRESETS,
    progress_cfg.PRESETS,
)


def _deep_merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def preset(name: str) -> PipelineConfig:
    """The named preset: 'quick' (CI, 2 CPU cores), 'default' (a laptop or one GPU), 'paper'."""
    if name not in PRESET_NAMES:
        raise ConfigError([f"unknown preset {name!r}; choose one of {', '.join(PRESET_NAMES)}"])
    data: dict[str, Any] = {"preset": name}
    for table in _STAGE_PRESETS:
        data = _deep_merge(data, table.get(name, {}))
    if name == "paper":
        # the paper's method wherever the code allows: every term beyond it at the paper's value
        data = _deep_merge(data, paper_overrides())
        data["render_backend"] = "auto"
    return PipelineConfig.model_validate(data)


def load_overrides(path: str | Path) -> dict[str, Any]:
    """Read a YAML or JSON config file into a dict of overrides."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError([f"config file {p} does not exist"])
    try:
        text = p.read_text()
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as e:
        raise ConfigError([f"config file {p} does not parse: {' '.join(str(e).split())}"]) from e
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError([f"config file {p} must hold a mapping at the top level"])
    return data


def resolve_config(
    preset_name: str = "default",
    config_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> PipelineConfig:
    """Preset, then the config file, then explicit overrides; validated."""
    data = preset(preset_name).model_dump()
    if config_file is not None:
        file_over = load_overrides(config_file)
        if "preset" in file_over and file_over["preset"] != preset_name:
            data = preset(str(file_over["preset"])).model_dump()
        data = _deep_merge(data, file_over)
    if overrides:
        data = _deep_merge(data, overrides)
    try:
        return PipelineConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(error_lines(e, config_file)) from e
