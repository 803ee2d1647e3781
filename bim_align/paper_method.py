"""The paper's method as settings: every place where ours differs from it, with the paper's value.

``PAPER_TERMS`` is the one list of those differences. The ``paper`` preset is the other presets with
every term set to the paper's value (``bim_align.config.preset``); docs/PRESETS.md and the README's
comparison table are generated from it (``bim_align.preset_table``), each with the measured effect of
switching the term to the paper's value and the command that measured it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class PaperTerm:
    """One difference between our method and the paper's, as a setting."""

    path: str
    """Dotted config path."""
    paper: Any
    """The value that is the paper's method; the ``paper`` preset holds it (``tests/test_presets.py``)."""
    meaning: str
    """What the setting does, in the comparison's words."""
    effect: str
    """What switching it to the paper's value was measured to do, with the command (or why it is not)."""


_SIL = (
    "coarse 1.50 / fine 0.38 px (7.4x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks "
    "and depth, from 8 deg / 8 %). With every term at the paper's value: coarse 7.22 / fine 5.10 px (100x). "
    "No-weights masks, whole pipeline, seeds 0-4: fine 0.71-0.94 px without it, 1.68-2.93 px with weight 30 "
    "(so every preset switches it off for geometric masks, the row below)"
)
PAPER_TERMS: tuple[PaperTerm, ...] = (
    PaperTerm(
        "init.verified",
        False,
        "hypothesise, ICP-refine and verify the initial candidates against the photos",
        "zoo tuning seeds 0-11 (`benchmarks/initial.py --zoo`): within 5 deg and 3 % on 12/12 sites, "
        "against 2/12 for the footprint score alone",
    ),
    PaperTerm(
        "init.use_up_prior",
        False,
        "the reconstruction's up direction breaks near-ties between candidates",
        "part of the yaw search's effect (next rows)",
    ),
    PaperTerm(
        "init.up_yaw_search",
        False,
        "up-constrained yaw search instead of the 24 PCA candidates",
        "generator seeds 0-4, whole pipeline: initial rotation 2-37 deg -> 0.1-5 deg (README accuracy table)",
    ),
    PaperTerm(
        "init.refine_steps_deg",
        [],
        "local footprint-score search after PCA",
        "not measured on its own (the paper's PCA alone leaves near-square footprints a few degrees off)",
    ),
    PaperTerm(
        "init.facade_planes",
        0,
        "a facade-only BIM is also put onto the as-built's largest vertical planes",
        "not measured on its own; only acts on a BIM thin along one axis",
    ),
    PaperTerm(
        "init.storey_shifts",
        False,
        "the best initial candidates are also tried a storey up and down (the BIM's floor levels' spacing)",
        "the initial stage alone on 20 tuning zoo reconstructions (`benchmarks/accuracy.py --zoo-seeds 0 1 2 3 4 5 "
        "6 7 8 9 10 11 18 19 23 31 35 42 43 47 --reuse --realign --init-only`): only zoo 47 (T-shaped frame, a basement, an "
        "unbuilt floor) changed, from a storey low (3.7 m at the centre, 14.4 px) to 0.17 m (0.92 px); its whole "
        "run 94x -> 1.67x manual",
    ),
    PaperTerm(
        "init.edge_tie_break",
        False,
        "the BIM's edges in the photos break near ties the depth verification cannot resolve",
        "tuning quick runs (`benchmarks/edge_tie.py`): zoo 2 (facade-only) initial rotation 179 -> 1 "
        "deg; zoo 7 unchanged (no clear lead); the other five tuning runs had no tie",
    ),
    PaperTerm(
        "coarse.icp_polish",
        False,
        "ICP-with-scale polish after the coarse phase",
        "generator seeds 0-4, whole pipeline: coarse 1.96 -> 0.62 px pooled (`benchmarks/accuracy.py`)",
    ),
    PaperTerm(
        "coarse.multi_start_margin",
        0.0,
        "coarse multi-start from the best few initial candidates when they nearly tie",
        "zoo 1000 (a validation site, so seen): fine 112 -> 0.31 px",
    ),
    PaperTerm(
        "coarse.keep_if_not_worse",
        False,
        "a phase hands on its start when its result verifies worse, or sinks the BIM into the ground, coarse",
        "a safety net, not an accuracy gain: only acts when a phase made things worse (issue 13's 7.4 -> 9.9 deg); "
        "the ground rule caught the coarse stage turning tuning zoo 18 (unbuilt floors) 180 deg by sinking it 23 %",
    ),
    PaperTerm(
        "fine.keep_if_not_worse",
        False,
        "a phase hands on its start when its result verifies worse, or sinks the BIM into the ground, fine",
        "as above",
    ),
    PaperTerm(
        "coarse.retry_sunk_without_not_built",
        False,
        "a phase whose result sank the BIM into the ground is refined again without the elements read not built",
        "tuning quick runs, unbuilt floors (`bim-align run` / `benchmarks/accuracy.py`, scored against the "
        "truth): zoo 6 fine 0.28 px (0.97x manual; without the retry both phases hand on their start), zoo 18 "
        "0.07 deg / 1.14x (before the ground rule a sunk twin won the multi-start: 180 deg), zoo 42 1.27x "
        "(before: sunk a storey); no other tuning site sank",
    ),
    PaperTerm(
        "fine.retry_sunk_without_not_built",
        False,
        "the same retry, fine",
        "as above (zoo 6's gain is the fine phase's retry)",
    ),
    PaperTerm(
        "coarse.retry_worse_without_not_built",
        False,
        "a phase whose result verified worse than its start is refined again without the elements read not built",
        "tuning quick runs, T-shaped steel frames with an unbuilt floor and a basement (`benchmarks/accuracy.py "
        "--zoo-seeds 11 23 35 47`): zoo 23 fine 2.59x -> 1.76x manual (both phases had handed on their start), "
        "zoo 35 1.97x -> 1.01x (the fine phase had); zoo 11 and 47, and the scaffold sites 7, 19, 31, 43: no "
        "phase handed on its start, unchanged",
    ),
    PaperTerm(
        "fine.retry_worse_without_not_built",
        False,
        "the same retry, fine",
        "as above",
    ),
    PaperTerm(
        "fine.edge_polish",
        False,
        "mask-free polish after the fine phase: the BIM's visible feature edges fitted to the photos' gradients",
        "tuning quick runs, fine px with the polish -> without (`benchmarks/edge_polish.py`): zoo 0 0.33 -> 0.69, "
        "zoo 1 0.24 -> 0.69, zoo 9 0.35 -> 0.46, generator seed 0 0.23 -> 0.48, demo 0.21 -> 0.14",
    ),
    PaperTerm(
        "fine.edge_split_check",
        False,
        "the edge fits on even and odd views referee the fine stage's sub-pixel shift check",
        "confidence only: without it the shift check alone called two good tuning runs (0.8x manual) low",
    ),
    PaperTerm(
        "coarse.pyramid_levels",
        1,
        "image pyramid, coarse",
        "coarse 0.22 / fine 0.07 px (1.30x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m)",
    ),
    PaperTerm(
        "coarse.lambda_silhouette",
        0.0,
        "silhouette term weight, coarse phase (its target is the phase's mask)",
        "see the fine row",
    ),
    PaperTerm(
        "fine.lambda_silhouette",
        0.0,
        (
            "silhouette term weight, fine phase: its target M3 is built from M1, "
            "the BIM at the coarse pose, so it pulls back towards the coarse pose"
        ),
        _SIL,
    ),
    PaperTerm(
        "fine.silhouette_with_projected_masks",
        None,
        ("fine silhouette weight when the masks come from the no-weights segmenter (None: the weight above)"),
        "see the row above",
    ),
    PaperTerm(
        "coarse.silhouette_band", 0.0, "band left out around the mesh outline, coarse", "see the fine row"
    ),
    PaperTerm(
        "fine.silhouette_band",
        0.0,
        "band left out around the mesh outline, fine",
        "coarse 0.34 / fine 0.06 px (1.28x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m)",
    ),
    PaperTerm(
        "coarse.calibrate_depth",
        False,
        (
            "depth residual valued at the mesh's own inverse depth (ours) instead "
            "of the calibrated depth prior alone, coarse"
        ),
        "see the fine row",
    ),
    PaperTerm(
        "fine.calibrate_depth",
        False,
        "the same, fine",
        "coarse 0.26 / fine 0.09 px (1.71x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m)",
    ),
    PaperTerm(
        "coarse.composite",
        "black",
        "background: the photo (ours) or black (the paper), coarse",
        "see the fine row",
    ),
    PaperTerm(
        "fine.composite",
        "black",
        "background: the photo (ours) or black (the paper), fine",
        "coarse 0.21 / fine 0.06 px (1.18x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m)",
    ),
    PaperTerm(
        "coarse.learn_geometry",
        True,
        "opacity, scale and rotation learnt (the paper) or frozen (ours), coarse",
        "see the fine row",
    ),
    PaperTerm(
        "fine.learn_geometry",
        True,
        "the same, fine",
        "coarse 0.24 / fine 0.06 px (1.20x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m)",
    ),
    PaperTerm(
        "coarse.sh_degree",
        3,
        "spherical-harmonics degree of the colours (standard 3DGS: 3), coarse",
        "see the fine row",
    ),
    PaperTerm(
        "fine.sh_degree",
        3,
        "the same, fine",
        "coarse 0.18 / fine 0.05 px (0.98x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m); no gain, 3x the colour parameters",
    ),
    PaperTerm("coarse.warmup_steps", 0, "learning-rate warm-up, coarse", "see the fine row"),
    PaperTerm(
        "fine.warmup_steps",
        0,
        "learning-rate warm-up, fine",
        "coarse 0.23 / fine 0.05 px (1.05x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m)",
    ),
    PaperTerm("coarse.early_stop_window", 0, "early stopping (0: off), coarse", "see the fine row"),
    PaperTerm(
        "fine.early_stop_window",
        0,
        "early stopping (0: off), fine",
        "coarse 0.25 / fine 0.05 px (1.00x ours' fine 0.05 px; `benchmarks/paper_terms.py --seeds 0`: exact masks and depth, from 8 deg / 8 % / 0.4 m); it saves steps, not accuracy",
    ),
    PaperTerm(
        "coarse.max_restarts",
        0,
        "restarts at half the learning rate after a divergence, coarse",
        "only acts after a divergence (the paper reports such a run as N/A)",
    ),
    PaperTerm("fine.max_restarts", 0, "the same, fine", "as above"),
    PaperTerm(
        "priors.m3_source",
        "M0",
        "what cuts M2 into M3: the paper's M0, or M0 where it has evidence",
        "`benchmarks/masks.py` (issue 14): the trusted/photo-consistent rules keep M3 at or above M1 where "
        "the no-weights M0 has holes",
    ),
)
"""Every difference between our method and the paper's that is a setting (README table, docs/PRESETS.md)."""


def paper_overrides() -> dict[str, dict[str, Any]]:
    """The paper's values as nested config overrides (section -> field -> value)."""
    out: dict[str, dict[str, Any]] = {}
    for term in PAPER_TERMS:
        section, field = term.path.split(".")
        out.setdefault(section, {})[field] = term.paper
    return out
