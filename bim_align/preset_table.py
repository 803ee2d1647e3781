"""``docs/PRESETS.md``: what each preset (quick, default, paper) sets, per stage, generated from the config.

``python3 -m bim_align.preset_table`` prints the page, ``--write`` writes it into ``docs/PRESETS.md``,
``--check`` exits 1 when the file and the config disagree (``tests/test_presets.py`` checks the same).
The page lists every setting whose value differs between the presets, then the terms and switches
beyond the paper's method with their values in every preset (most are on in ``paper`` as well).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from bim_align.config import PRESET_NAMES, PipelineConfig, preset

DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "PRESETS.md"

BEYOND_PAPER: tuple[tuple[str, str], ...] = (
    ("coarse.lambda_silhouette", "silhouette term weight, coarse phase"),
    ("fine.lambda_silhouette", "silhouette term weight, fine phase"),
    ("fine.silhouette_with_projected_masks", ("fine silhouette weight when the masks come from the no-weights "
                                             "segmenter (None: the weight above)")),
    ("coarse.mask", "coarse phase's mask, which is also the silhouette term's target"),
    ("fine.mask", ("fine phase's mask, which is also the silhouette term's target: M3 is built from M1, the "
                  "BIM rendered at the coarse pose, so the term pulls the fine phase back towards the coarse pose")),
    ("coarse.silhouette_band", "band left out around the mesh outline, coarse"),
    ("fine.silhouette_band", "band left out around the mesh outline, fine"),
    ("coarse.calibrate_depth", "mesh-calibrated depth, coarse"),
    ("fine.calibrate_depth", "mesh-calibrated depth, fine"),
    ("coarse.composite", "background: the photo (ours) or black (the paper), coarse"),
    ("fine.composite", "background: the photo (ours) or black (the paper), fine"),
    ("coarse.learn_geometry", "false: opacity, scale and rotation frozen, coarse"),
    ("fine.learn_geometry", "false: opacity, scale and rotation frozen, fine"),
    ("coarse.warmup_steps", "learning-rate warm-up, coarse"),
    ("fine.warmup_steps", "learning-rate warm-up, fine"),
    ("coarse.early_stop_window", "early stopping (0: off), coarse"),
    ("fine.early_stop_window", "early stopping (0: off), fine"),
    ("coarse.max_restarts", "restarts after a divergence, coarse"),
    ("fine.max_restarts", "restarts after a divergence, fine"),
    ("coarse.keep_if_not_worse", "a phase hands on its start when its result verifies worse, coarse"),
    ("fine.keep_if_not_worse", "a phase hands on its start when its result verifies worse, fine"),
    ("coarse.multi_start_margin", "coarse multi-start when the initial candidates nearly tie"),
    ("coarse.icp_polish", "ICP-with-scale polish after the coarse phase"),
    ("coarse.pyramid_levels", "image pyramid, coarse"),
    ("init.up_yaw_search", "up-constrained yaw search instead of the 24 PCA candidates"),
)
"""Settings by dotted path, with what they mean for the comparison with the paper (README, issue 18)."""


def flatten(cfg: BaseModel, prefix: str = "") -> dict[str, tuple[Any, str]]:
    """Dotted path -> (value, the field's docstring) for every leaf setting of ``cfg``."""
    out: dict[str, tuple[Any, str]] = {}
    for name, field in type(cfg).model_fields.items():
        value = getattr(cfg, name)
        if isinstance(value, BaseModel):
            out.update(flatten(value, f"{prefix}{name}."))
        else:
            out[f"{prefix}{name}"] = (value, " ".join((field.description or "").split()))
    return out


def preset_settings() -> dict[str, dict[str, tuple[Any, str]]]:
    """Preset name -> its flattened settings."""
    return {name: flatten(preset(name)) for name in PRESET_NAMES}


def _cell(v: Any) -> str:
    if isinstance(v, float) and v.is_integer() and abs(v) >= 1e4:
        v = int(v)
    text = f"{v:_}" if isinstance(v, int) and not isinstance(v, bool) and abs(v) >= 10_000 else str(v)
    return "`" + text.replace("|", "\\|") + "`"


def _section(path: str) -> str:
    head, _, rest = path.partition(".")
    return head if rest else "pipeline"


def _table(paths: list[str], settings: dict[str, dict[str, tuple[Any, str]]],
           notes: dict[str, str] | None = None) -> list[str]:
    names = list(settings)
    lines = ["| setting | " + " | ".join(names) + " | what it is |", "|---" * (len(names) + 2) + "|"]
    for p in paths:
        doc = (notes or {}).get(p) or settings[names[0]][p][1]
        lines.append(f"| `{p}` | " + " | ".join(_cell(settings[n][p][0]) for n in names) + " | "
                     + doc.replace("|", "\\|") + " |")
    return lines


def presets_markdown() -> str:
    """The whole of ``docs/PRESETS.md``."""
    settings = preset_settings()
    first = settings[PRESET_NAMES[0]]
    differing = [p for p in first if p != "preset" and len({repr(settings[n][p][0]) for n in PRESET_NAMES}) > 1]
    out = ["# Presets", "",
           ("Generated from the config by `python3 -m bim_align.preset_table --write`; do not edit by hand "
            "(`tests/test_presets.py` fails when this page and the config disagree)."), "",
           ("`quick`: CI and the demo on two CPU cores. `default`: a laptop or one GPU. `paper`: the paper's "
            "numbers (P, K, iterations, learning rates, masks); the terms beyond the paper listed in the second "
            "part are on in it too unless its column says otherwise. "
            f"{len(differing)} settings differ between the presets; every other one has the same value in "
            "all three (see the docstrings in each stage's `config.py`)."), "",
           "## What differs between the presets, per stage", ""]
    sections: dict[str, list[str]] = {}
    for p in differing:
        sections.setdefault(_section(p), []).append(p)
    for sec in [s for s in ("pipeline", *PipelineConfig.model_fields) if s in sections]:
        out += [f"### {sec}", "", *_table(sections[sec], settings), ""]
    out += ["## Beyond the paper: terms and switches in every preset", "",
            *_table([p for p, _ in BEYOND_PAPER], settings, dict(BEYOND_PAPER)), ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m bim_align.preset_table", description=__doc__.splitlines()[0])
    group = ap.add_mutually_exclusive_group()
    group.add_argument("--write", action="store_true", help=f"write {DOC_PATH}")
    group.add_argument("--check", action="store_true", help=f"exit 1 when {DOC_PATH} is out of date")
    args = ap.parse_args(argv)
    text = presets_markdown()
    if args.write:
        DOC_PATH.write_text(text)
    elif args.check:
        current = DOC_PATH.read_text() if DOC_PATH.is_file() else ""
        if current != text:
            print(f"{DOC_PATH} is out of date: run python3 -m bim_align.preset_table --write", file=sys.stderr)
            return 1
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
