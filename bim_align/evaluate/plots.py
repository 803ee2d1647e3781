"""Report figures as PNG bytes (matplotlib, Agg canvas: no display, no global pyplot state).

Each function takes plain data (lists, dicts as read from alignment.json / metrics.json / run.json)
and returns PNG bytes, or ``None`` when there is nothing to plot, so a partial run still reports.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

STAGE_COLORS = {
    "init": "#e62828",
    "icp": "#ff9600",
    "coarse": "#e6b800",
    "fine": "#006eff",
    "manual": "#3cc83c",
    "oracle": "#555555",
}

# The trainer writes short keys; the report contract names longer ones. Accept both.
_ALIASES = {
    "loss": ("loss",),
    "log_scale": ("log_scale", "log_s"),
    "rot_deg": ("rot_deg", "angle_deg"),
    "trans": ("trans", "t"),
    "lr": ("lr",),
}


def _png(fig: Figure) -> bytes:
    FigureCanvasAgg(fig)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    return buf.getvalue()


def _series(hist: Mapping[str, Any], key: str) -> np.ndarray | None:
    for k in _ALIASES.get(key, (key,)):
        v = hist.get(k)
        if v is None or len(v) == 0:
            continue
        try:
            a = np.asarray(v, dtype=np.float64)
        except (TypeError, ValueError):
            return None
        if a.ndim == 2:  # a translation vector per step: plot its norm
            a = np.linalg.norm(a, axis=1)
        return a if a.ndim == 1 else None
    return None


def history_keys_present(hist: Mapping[str, Any]) -> list[str]:
    return [k for k in ("loss", "log_scale", "rot_deg", "trans", "lr") if _series(hist, k) is not None]


def history_figure(histories: Mapping[str, Mapping[str, Any]]) -> bytes | None:
    """Loss and Sim(3) parameters against step, one line per stage (coarse, fine, ...).

    Panels: loss (log axis), log s, rotation angle (deg), |t| (SfM units).
    """
    panels = [
        ("loss", "loss"),
        ("log_scale", "log s"),
        ("rot_deg", "rotation (deg)"),
        ("trans", "|t| (SfM units)"),
    ]
    usable = {s: h for s, h in histories.items() if isinstance(h, Mapping) and _series(h, "loss") is not None}
    if not usable:
        return None
    fig = Figure(figsize=(11, 6.5))
    axes = fig.subplots(2, 2).ravel()
    for ax, (key, title) in zip(axes, panels):
        drawn = False
        for stage, h in usable.items():
            y = _series(h, key)
            if y is None:
                continue
            x = _series(h, "step")
            x = x if x is not None and len(x) == len(y) else np.arange(len(y))
            ax.plot(x, y, label=stage, color=STAGE_COLORS.get(stage))
            drawn = True
        if key == "loss" and drawn and all(np.all(_series(h, "loss") > 0) for h in usable.values()):
            ax.set_yscale("log")
        ax.set_title(title if drawn else f"{title}: not recorded")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
        if drawn:
            ax.legend()
    fig.suptitle("Coarse and fine optimisation")
    # Fixed margins: constrained/tight layout cost seconds per figure on a loaded 2-core machine.
    fig.subplots_adjust(left=0.07, right=0.98, top=0.91, bottom=0.08, hspace=0.38, wspace=0.2)
    return _png(fig)


def candidates_figure(candidates: Sequence[Mapping[str, Any]], chosen: int | None = None) -> bytes | None:
    """Footprint score of each of the 24 initial rotation candidates; the chosen one highlighted."""
    rows = [
        (int(c["rotation_index"]), float(c["score"]))
        for c in candidates
        if "rotation_index" in c and c.get("score") is not None and math.isfinite(float(c["score"]))
    ]
    if not rows:
        return None
    rows.sort()
    idx = [r[0] for r in rows]
    score = [r[1] for r in rows]
    best = chosen if chosen is not None else idx[int(np.argmax(score))]
    fig = Figure(figsize=(10, 3.2))
    ax = fig.subplots()
    ax.bar(idx, score, color=["#006eff" if i == best else "#9aa5b1" for i in idx])
    ax.set_xlabel("rotation candidate")
    ax.set_ylabel("score")
    ax.set_xticks(idx)
    ax.set_title(f"Initial alignment candidates (chosen: {best})")
    ax.grid(axis="y", alpha=0.3)
    fig.subplots_adjust(left=0.08, right=0.98, top=0.88, bottom=0.16)
    return _png(fig)


def stage_times_figure(times: Mapping[str, float]) -> bytes | None:
    """Horizontal bars of per-stage wall time (s)."""
    items = [(k, float(v)) for k, v in times.items() if v is not None and math.isfinite(float(v))]
    if not items:
        return None
    fig = Figure(figsize=(8, 0.45 * len(items) + 1.2))
    ax = fig.subplots()
    names = [k for k, _ in items][::-1]
    vals = [v for _, v in items][::-1]
    ax.barh(names, vals, color="#5b7fa6")
    for y, v in enumerate(vals):
        ax.text(v, y, f" {v:.1f} s", va="center", fontsize=8)
    ax.set_xlabel("wall time (s)")
    ax.set_title("Stage wall times")
    ax.grid(axis="x", alpha=0.3)
    ax.set_xlim(0, max(vals) * 1.15)
    fig.subplots_adjust(
        left=0.2, right=0.97, top=1 - 0.5 / fig.get_figheight(), bottom=0.55 / fig.get_figheight()
    )
    return _png(fig)


def error_histograms_figure(per_image: Mapping[str, Mapping[str, Mapping[str, float]]]) -> bytes | None:
    """Histograms of per-image RMSE per stage: ``per_image[stage] = {"px": {img: v}, "cm": {img: v}}``.

    Log-spaced bins: the initial alignment is often two orders of magnitude worse than the fine one.
    """
    units = [("px", "2D reprojection RMSE per image (px)"), ("cm", "3D RMSE per image (cm)")]
    have = {
        u: {
            s: np.array([v for v in d.get(u, {}).values() if v is not None and math.isfinite(v) and v > 0])
            for s, d in per_image.items()
        }
        for u, _ in units
    }
    have = {u: {s: a for s, a in d.items() if len(a)} for u, d in have.items()}
    have = {u: d for u, d in have.items() if d}
    if not have:
        return None
    fig = Figure(figsize=(11, 3.6))
    axes = np.atleast_1d(fig.subplots(1, len(have)))
    for ax, (u, title) in zip(axes, [x for x in units if x[0] in have]):
        allv = np.concatenate(list(have[u].values()))
        lo, hi = allv.min(), allv.max()
        if hi <= lo:
            hi = lo * 1.1 + 1e-9
        bins = np.geomspace(lo * 0.9, hi * 1.1, 30)
        for s, a in have[u].items():
            ax.hist(
                a,
                bins=bins,
                histtype="step",
                linewidth=1.8,
                label=f"{s} (n={len(a)})",
                color=STAGE_COLORS.get(s),
            )
        ax.set_xscale("log")
        ax.set_xlabel(title)
        ax.set_ylabel("images")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("Per-image error distributions")
    fig.subplots_adjust(left=0.07, right=0.98, top=0.86, bottom=0.16, wspace=0.2)
    return _png(fig)
