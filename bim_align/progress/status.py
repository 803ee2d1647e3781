"""The per-element verdict and its record (one row of ``progress/elements.json`` / ``.csv``)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from bim_align.progress.config import ProgressConfig

Status = Literal["built", "not_built", "partial", "deviating", "not_visible"]
Reason = Literal["unseen", "no_evidence", "indistinct", "thin"]
STATUSES: tuple[str, ...] = ("built", "deviating", "partial", "not_built", "not_visible")
STATUS_COLORS: dict[str, str] = {
    "built": "#2e9e44",
    "deviating": "#f08c00",
    "partial": "#e8c81e",
    "not_built": "#d62828",
    "not_visible": "#9aa5b1",
}
"""The one colour of each status (pictures, GLB, report tables); elements without a record are light grey."""
NO_RECORD_COLOR = "#dde3ea"


def status_rgb(status: str | None) -> tuple[float, float, float]:
    """The status colour as RGB in 0-1 (``NO_RECORD_COLOR`` for None or an unknown status)."""
    h = STATUS_COLORS.get(status or "", NO_RECORD_COLOR).lstrip("#")
    return tuple(int(h[i : i + 2], 16) / 255.0 for i in (0, 2, 4))  # type: ignore[return-value]


class Deviation(BaseModel):
    """Distances of the element's nearby as-built points, in cm (BIM units when alpha is unknown)."""

    model_config = ConfigDict(extra="forbid")
    median: float | None = None
    """Median signed distance along the face normals (positive: outside the BIM surface)."""
    p95: float | None = None
    """95th percentile of the absolute distance."""
    offset: float | None = None
    """Length of the fitted rigid offset (what makes an element deviating)."""
    offset_vector: list[float] | None = None
    """The fitted offset in BIM axes; unobservable directions are 0."""
    offset_se: float | None = None
    """Standard error of the offset's length from its points alone (count and residual spread)."""
    offset_p: float | None = None
    """Chance of an offset this large from noise alone (the standard error plus the survey's systematic
    floor); deviating needs it at most ``deviation_significance``."""


class ElementProgress(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: str
    """IFC GlobalId, or the mesh node name."""
    name: str | None = None
    ifc_class: str | None = None
    storey: str | None = None
    status: Status
    visible_fraction: float
    """Share of the element's surface samples that at least ``min_views`` registered views see."""
    supported_fraction: float
    """Share of the visible samples with an as-built point within the support tolerance."""
    free_space_fraction: float | None = None
    """Share of the visible samples that depth maps see through (unsupported); None without depth maps."""
    distinct_fraction: float | None = None
    """Share of the visible samples with no other element's surface within the support tolerance
    (``progress/indistinct.py``); None when the indistinct rule is off."""
    silhouette_fraction: float | None = None
    """Share of the element's observations (visible sample, seeing view) within the silhouette probe of
    an edge of the BIM in that view (``progress.silhouette_probe_spacings``); None when the probe is off.
    From ``progress.thin_silhouette_fraction`` up the element is thin for the survey's resolution."""
    bleed_band_fraction: float | None = None
    """Share of the visible samples next to a supported neighbour, where its points bleed onto this
    element (``progress.bleed_band_spacings``; None when off). When enough of its observations lie
    outside the band, supported_fraction and free_space_fraction are those of the samples outside it."""
    reason: Reason | None = None
    """Why an element got no verdict (not_visible): ``unseen`` (too little of it in view),
    ``no_evidence`` (the dense stage left a hole there: too little of it supported or seen through, or
    unsupported and seen through on less than ``not_built_free_fraction``), ``indistinct`` (all of its
    visible surface lies within the tolerance of another element, whose points could be what supports it) or
    ``thin`` (a few cloud spacings wide in the photos, not supported, and not seen through clearly
    enough: stereo loses a built part that thin about as often as it sees past an unbuilt one)."""
    deviation_cm: Deviation = Field(default_factory=Deviation)
    n_points: int = 0
    """As-built points within the deviation radius whose closest BIM face is this element's."""
    n_samples: int = 0
    """Surface samples drawn on the element."""


def classify(
    visible_fraction: float,
    n_visible: int,
    supported_fraction: float,
    free_space_fraction: float | None,
    offset: float | None,
    n_points: int,
    deviation_tolerance: float,
    cfg: ProgressConfig,
    offset_p: float | None = None,
    n_distinct: int | None = None,
    silhouette_fraction: float | None = None,
) -> Status:
    """The status of ``judge`` (without its reason)."""
    return judge(
        visible_fraction,
        n_visible,
        supported_fraction,
        free_space_fraction,
        offset,
        n_points,
        deviation_tolerance,
        cfg,
        offset_p,
        n_distinct,
        silhouette_fraction,
    )[0]


def is_thin(silhouette_fraction: float | None, cfg: ProgressConfig) -> bool:
    """An element is thin for the survey's resolution when enough of its observations lie next to a
    silhouette of the BIM (``thin_silhouette_fraction``; never when the probe is off: None)."""
    return silhouette_fraction is not None and silhouette_fraction >= cfg.thin_silhouette_fraction


def judge(
    visible_fraction: float,
    n_visible: int,
    supported_fraction: float,
    free_space_fraction: float | None,
    offset: float | None,
    n_points: int,
    deviation_tolerance: float,
    cfg: ProgressConfig,
    offset_p: float | None = None,
    n_distinct: int | None = None,
    silhouette_fraction: float | None = None,
) -> tuple[Status, Reason | None]:
    """(status, reason for no verdict) from the measurements; ``offset`` and ``deviation_tolerance``
    in the same unit.

    ``offset_p``: the chance of so large an offset from the noise alone (``offset_significance``); a
    built element deviates when its offset reaches the tolerance and, where ``offset_p`` is given,
    is also significant at ``deviation_significance``.

    With depth maps (``free_space_fraction`` not None) support is judged over the observed samples
    (supported or seen through), so a hole of the dense cloud is no evidence of absence; and not_built
    needs ``not_built_free_fraction`` of the visible samples seen through (else ``no_evidence``).

    ``n_distinct``: visible samples with no other element within the support tolerance. Below
    ``min_distinct_samples`` a built, partial or deviating verdict is withdrawn (``indistinct``):
    the support may be a neighbour's points. not_built stands.

    ``silhouette_fraction``: the share of the element's observations next to a silhouette of the BIM.
    From ``thin_silhouette_fraction`` up the element is thin: it is not_built only when at least
    ``thin_free_space_fraction`` of its visible samples are seen through, and gets no partial verdict
    (``thin``): stereo windows straddling it take the background's depth whether it stands or not.
    """
    if n_visible < cfg.min_visible_samples or visible_fraction < cfg.min_visible_fraction:
        return "not_visible", "unseen"
    share = supported_fraction
    if free_space_fraction is not None:
        observed = supported_fraction + free_space_fraction
        if observed < cfg.min_evidence_fraction:
            return "not_visible", "no_evidence"
        share = supported_fraction / observed
    thin = is_thin(silhouette_fraction, cfg)
    if share < cfg.not_built_fraction:
        if thin and (free_space_fraction or 0.0) < cfg.thin_free_space_fraction:
            return "not_visible", "thin"
        if free_space_fraction is not None and free_space_fraction < cfg.not_built_free_fraction:
            return "not_visible", "no_evidence"
        return "not_built", None
    if n_distinct is not None and n_distinct < cfg.min_distinct_samples:
        return "not_visible", "indistinct"
    if share < cfg.built_fraction:
        return ("not_visible", "thin") if thin else ("partial", None)
    significant = offset_p is None or offset_p <= cfg.deviation_significance
    enough = offset is not None and n_points >= cfg.min_deviation_points and offset >= deviation_tolerance
    if enough and significant:
        return "deviating", None
    return "built", None
