"""Config of the per-element progress stage (issue 17).

Tolerances are in centimetres (converted to BIM units with alpha, then to the SfM frame with the
alignment's scale); where the BIM's unit is unknown the ``*_rel`` fields, shares of the BIM's
bounding-box diagonal, stand in. Defaults come from the synthetic generator, where the truth is
known: every element deviates from the BIM by a rigid offset of sigma 0.8 cm per axis (clipped at
2 cm), a few zoo elements are displaced by 1-5 cm (``displace``), and the quick survey's CPU dense
cloud lies within a few cm of the surface.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from bim_align.configbase import StageConfig


class ProgressConfig(StageConfig):
    n_samples: int = Field(100_000, ge=1_000, le=10_000_000)
    """Surface samples on the whole BIM (area-weighted), on which visibility and support are measured."""
    min_samples_per_element: int = Field(64, ge=1, le=100_000)
    """Every element gets at least this many samples, so small elements are measured too."""
    seed: int = Field(0, ge=0)
    """Seed of the surface sampling."""
    min_views: int = Field(2, ge=1, le=1000)
    """Registered views that must see a sample for it to count as visible (dense stereo needs two)."""
    max_incidence_deg: float = Field(80.0, gt=0.0, le=90.0)
    """A view sees a sample only when its ray meets the surface at most this far from the normal."""
    hit_tolerance_rel: float = Field(0.002, gt=0.0, le=0.1)
    """The first ray hit must lie within this share of the sample's distance (else something occludes it)."""
    cloud: Literal["dense", "building"] = "dense"
    """As-built evidence: the whole dense cloud, or only the extracted building cluster."""
    support_tolerance_cm: float = Field(10.0, gt=0.0, le=1000.0)
    """A visible sample is supported when an as-built point lies within this distance of it."""
    support_tolerance_rel: float = Field(0.004, gt=0.0, le=0.5)
    """The same, as a share of the BIM diagonal, when the BIM's unit is unknown."""
    support_spacing_factor: float = Field(1.5, ge=0.0, le=20.0)
    """The support tolerance is at least this many median point spacings of the as-built cloud (on the
    quick generator survey, spacing 16 cm: 2 let stray points support removed columns, 1 left built
    walls partial)."""
    built_fraction: float = Field(0.5, gt=0.0, le=1.0)
    """An element is built when at least this share of its observed samples is supported (observed:
    supported, or seen through by a depth map; without depth maps: every visible sample)."""
    not_built_fraction: float = Field(0.2, ge=0.0, le=1.0)
    """An element is not built when less than this share of its observed samples is supported."""
    use_depth_maps: bool = True
    """Use the dense stage's per-view depth maps (dense/depth/) to tell free space from holes."""
    min_free_space_views: int = Field(1, ge=1, le=1000)
    """An unsupported visible sample is free space when at least this many views' depth maps see
    past it (and more views see past it than agree with it)."""
    min_evidence_fraction: float = Field(0.2, ge=0.0, le=1.0)
    """With depth maps: below this observed share of its visible samples an element gets no verdict
    (not_visible): the dense stage left a hole there, which says nothing about the element."""
    indistinct_distance_factor: float = Field(0.5, ge=0.0, le=10.0)
    """A visible sample is indistinct when another element's surface lies within this many support
    tolerances of it (0 turns the rule off): an as-built point there may be the neighbour's. An
    element with fewer than ``min_distinct_samples`` distinct visible samples gets no built, partial
    or deviating verdict (not_visible, reason ``indistinct``); not_built stands. Tuning (quick
    n_samples, true alignment; generated Schependomlaan ground floor seed 0, 151 parts of 10 walls
    removed, and the same site with none removed): at 0.5 removed parts read built 54 -> 33,
    not_built 66 -> 66; standing parts lost their verdict 93 of 526 (115 of 658 with none removed:
    short blocks between others, mortar beds, levelling courses); at 1.0 built 54 -> 29 for 147 of
    526 lost. Zoo 0, 1, 2, 7, 9 and the displaced zoo 0, 3, 9: 1 of 1497 visible lost."""
    min_distinct_samples: int = Field(1, ge=1)
    """Distinct visible samples an element needs for a built, partial or deviating verdict."""
    indistinct_max_surface_samples: int = Field(2_000_000, ge=10_000, le=50_000_000)
    """At most this many points stand for the BIM's surface in the indistinct test (about a third of
    the tolerance apart where the budget allows)."""
    silhouette_probe_spacings: float = Field(2.0, ge=0.0, le=50.0)
    """Probe distance, in as-built cloud spacings, of the silhouette test (``visibility.silhouette_probes``):
    a sample seen within it of a silhouette of the BIM is next to one in that view (0: off). With
    ``thin_free_space_fraction``, chosen on 16 tuning zoo sites (seeds 0, 1, 6, 11, 13, 16, 18, 20, 23, 25,
    30, 32, 35, 36, 42, 47; quick, true alignment; 3,346 elements in view): off -> 1.5 / 2 spacings,
    accuracy 0.964 -> 0.980 / 0.983, not_built precision 0.947 -> 0.959 / 0.973, recall 0.910 -> 0.938 /
    0.938 (built columns called not_built 25 -> 18 / 12; unbuilt elements found 446 -> 426 / 426)."""
    thin_silhouette_fraction: float = Field(0.5, ge=0.0, le=1.0)
    """An element with at least this share of its observations next to a silhouette is thin."""
    thin_free_space_fraction: float = Field(0.6, ge=0.0, le=1.0)
    """A thin element is not_built only when at least this share of its visible samples is seen
    through; below it, and when not supported enough to be built, it gets no verdict (``thin``). On the
    tuning zoo, unbuilt columns were seen through on 64-95 % (10th-90th percentile), built ones the dense
    stage lost on 20-67 %; 0.5 / 0.6 / 0.7 at a probe of 2 spacings: precision 0.962 / 0.966 / 0.969,
    unbuilt elements found 432 / 426 / 408."""
    not_built_free_fraction: float = Field(0.3, ge=0.0, le=1.0)
    """A not_built verdict needs at least this share of the element's judged visible samples seen through
    (positive evidence of absence); below it, an unsupported element gets no verdict (``no_evidence``).
    Thin elements have their own bar (``thin_free_space_fraction``). On 24 tuning zoo sites (0-11 with 6
    displaced elements each, 13, 16, 18, 20, 23, 25, 30, 32, 35, 36, 42, 47; quick, true alignment, the
    bleed band at 6): 0 / 0.3 / 0.4 / 0.5 found 435 / 430 / 420 / 411 unbuilt elements for 17 / 9 / 7 /
    5 false not_built (built columns the dense stage lost, seen through on 21-49 % of them)."""
    bleed_band_spacings: float = Field(6.0, ge=0.0, le=100.0)
    """Width, in as-built cloud spacings, of the band next to a supported neighbour where that
    neighbour's points bleed onto an element (``bleed``; 0: off). An element that is not thin is judged
    on its samples outside the band when ``bleed_min_clear_fraction`` of its observed samples lie there
    and ``bleed_clear_free_fraction`` of them are seen through. On the 24 tuning sites above (without
    ``not_built_free_fraction``) 0 / 4 / 6 / 8 / 10 spacings found 421 / 436 / 435 / 436 / 433 unbuilt
    elements, not_built precision 0.961 / 0.962 (17 false) at every width: the walls of unbuilt storeys
    (zoo 6, 18, 42) whose lowest metre the slab edge's smear supported, read partial before."""
    bleed_min_clear_fraction: float = Field(0.25, ge=0.0, le=1.0)
    """Share of an element's observed samples that must lie outside the bleed band for it to be judged
    on those alone."""
    bleed_clear_free_fraction: float = Field(0.7, ge=0.0, le=1.0)
    """...and the share of its visible samples outside the band that the depth maps see through: the
    band's support is a neighbour's bleed only when the element's surface beyond it is seen to be empty
    (a textureless built wall has its points near its edges too, and holes, not free space, between: on
    tuning zoo 1 one such wall read not_built without this). 0.6 / 0.7 / 0.8 found 437 / 435 / 433 at
    6 spacings, 17 false each."""
    min_visible_fraction: float = Field(0.05, ge=0.0, le=1.0)
    """Below this visible share of its surface an element is not visible (no verdict)."""
    min_visible_samples: int = Field(10, ge=1)
    """An element needs at least this many visible samples for a verdict."""
    deviation_radius_cm: float = Field(10.0, gt=0.0, le=1000.0)
    """As-built points within this distance of an element's surface are its points (deviation statistics)."""
    deviation_radius_rel: float = Field(0.004, gt=0.0, le=0.5)
    """The same, as a share of the BIM diagonal, when the BIM's unit is unknown."""
    deviation_tolerance_cm: float = Field(1.0, gt=0.0, le=1000.0)
    """A built element is deviating only when its fitted rigid offset is at least this long (issue 17:
    displacements from 1 cm count) and also significant (``deviation_significance``)."""
    deviation_tolerance_rel: float = Field(0.0004, gt=0.0, le=0.5)
    """The same, as a share of the BIM diagonal, when the BIM's unit is unknown."""
    deviation_significance: float = Field(1e-6, gt=0.0, lt=1.0)
    """A built element deviates only when an offset this large has at most this chance under the
    noise: its own standard error (from its points' count and residual spread) plus the survey's
    systematic floor, measured on all fitted elements (most stand where the BIM puts them). The
    offsets' tails are heavier than the Gaussian model's: on the quick tuning zoo (0-3, 7, 9, true
    and run alignments, ~2000 built elements in view) 1e-3 called 49 built elements deviating,
    1e-4 20, 1e-6 1."""
    min_deviation_points: int = Field(30, ge=3)
    """An element's offset is fitted (and can make it deviating) only from at least this many points."""
    observable_eigen_fraction: float = Field(0.05, gt=0.0, lt=1.0)
    """Offset directions whose share of the points' normal scatter is below this are unobservable
    (a wall seen on one face only constrains its offset along the normal): they are reported as 0."""
    las_resolution_cm: float = Field(0.1, gt=0.0, le=100.0)
    """Coordinate resolution of the LAS/LAZ output (its integer scale), in cm."""
    write_las: bool = True
    """Write ``bim_frame/asbuilt.laz`` (needs laspy with a LAZ backend)."""
    write_ifc: bool = True
    """Write ``progress/progress.ifc`` for IFC inputs."""
    write_glb: bool = True
    """Write ``progress/elements.glb`` (the BIM coloured by status with the as-built points)."""
    glb_max_points: int = Field(200_000, ge=0, le=10_000_000)
    """As-built points in elements.glb at most (a seeded subsample: a viewer needs no more, the report embeds it)."""

    @model_validator(mode="after")
    def _ordered(self) -> ProgressConfig:
        if self.not_built_fraction > self.built_fraction:
            raise ValueError(
                f"progress.not_built_fraction ({self.not_built_fraction}) must not exceed "
                f"progress.built_fraction ({self.built_fraction})"
            )
        return self


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"progress": {"n_samples": 50_000}},
    "default": {"progress": {}},
    "paper": {"progress": {}},
}
