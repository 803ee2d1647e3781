"""The indistinct rule (issue 17): an element whose whole visible surface lies within the support
tolerance of another element gets no positive verdict, because its support may be the neighbour's
points. A missing 4 cm bed on a standing block read as built under the old rule."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.geometry import element_boxes, ring_cameras

from bim_align.progress.assess import assess_elements
from bim_align.progress.config import ProgressConfig
from bim_align.progress.elements import ElementInfo
from bim_align.progress.indistinct import distinct_samples
from bim_align.progress.status import judge
from bim_align.progress.visibility import sample_elements

# name -> (lo, hi) in metres; the BIM is in metres (alpha 100 cm per unit), BIM frame = SfM frame.
BOXES = {
    "Block": ((0.0, 0.0, 0.0), (4.0, 4.0, 1.0)),  # built
    "Bed": ((1.0, 1.0, 1.0), (3.0, 3.0, 1.04)),  # on Block's top, missing: 4 cm, inside the tolerance
    "Far": ((8.0, 0.0, 0.0), (10.0, 2.0, 1.0)),  # missing, nothing near
    "FarBed": ((8.5, 0.5, 1.0), (9.5, 1.5, 1.04)),  # missing too, on a missing element: no support at all
}
BUILT = ("Block",)


def _mesh(names):
    return element_boxes([BOXES[n] for n in names])


def _asbuilt_cloud(noise: float = 0.02, seed: int = 0) -> np.ndarray:
    """Points on the built block only, 3 cm apart, with noise along the face normals."""
    V, F, fe = _mesh(BUILT)
    s = sample_elements(V, F, fe, 1, 40_000, 1, seed)
    rng = np.random.default_rng(seed)
    return s.points + s.normals * rng.normal(0.0, noise, (len(s.points), 1))


@pytest.fixture(scope="module")
def scene() -> dict:
    names = list(BOXES)
    V, F, fe = _mesh(names)
    infos = [ElementInfo(id=n, name=n, ifc_class="IfcBuildingElementPart", storey=None) for n in names]
    args = (
        V,
        F,
        fe,
        infos,
        np.eye(4),
        ring_cameras((5.0, 2.0, 0.5), elevation=0.8, phase=0.0),
        _asbuilt_cloud(),
        100.0,
    )
    return {"new": _statuses(args), "old": _statuses(args, indistinct_distance_factor=0.0)}


def _statuses(args: tuple, **cfg) -> dict:
    res = assess_elements(*args, ProgressConfig(n_samples=20_000, **cfg))
    return {e.id: e for e in res.elements}


def test_missing_bed_on_a_standing_block_is_not_called_built(scene: dict) -> None:
    old = scene["old"]
    # The old rule: the block's noise supports the missing bed (why the rule exists).
    assert old["Bed"].status in ("built", "partial")
    assert old["Bed"].supported_fraction > 0.5
    new = scene["new"]
    assert new["Bed"].status == "not_visible"
    assert new["Bed"].reason == "indistinct"
    assert new["Bed"].distinct_fraction == 0.0


def test_distinct_elements_keep_their_verdicts(scene: dict) -> None:
    new = scene["new"]
    assert new["Block"].status == "built"
    assert new["Block"].reason is None
    assert 0.0 < new["Block"].distinct_fraction < 1.0  # its top next to the bed is indistinct
    assert new["Far"].status == "not_built"
    # An indistinct element with no support at all stays not_built: a neighbour can fake support,
    # not take it away.
    assert new["FarBed"].distinct_fraction == 0.0
    assert new["FarBed"].status == "not_built"


def test_distinct_samples_measures_the_distance_to_other_elements() -> None:
    V, F, fe = _mesh(["Block", "Far"])  # 4 m apart along x
    pts = np.array([[4.0, 2.0, 0.5], [6.0, 1.0, 0.5], [7.95, 1.0, 0.5], [2.0, 2.0, 1.0]])
    el = np.array([0, 0, 0, 0])
    ok = distinct_samples(pts, el, V, F, fe, 2, 0.1, 100_000)
    # On Block's face, 4 m from Far: distinct; 5 cm from Far's face: not; on Block's own top: distinct.
    assert ok.tolist() == [True, True, False, True]
    assert distinct_samples(pts, el, V, F, fe, 2, 4.5, 100_000)[0] == np.False_


def test_judge_reasons() -> None:
    cfg = ProgressConfig()
    assert judge(0.01, 100, 0.9, None, None, 0, 1.0, cfg) == ("not_visible", "unseen")
    assert judge(0.6, 100, 0.05, 0.05, None, 0, 1.0, cfg) == ("not_visible", "no_evidence")
    assert judge(0.6, 100, 0.9, None, None, 0, 1.0, cfg, n_distinct=0) == ("not_visible", "indistinct")
    assert judge(0.6, 100, 0.05, None, None, 0, 1.0, cfg, n_distinct=0) == ("not_built", None)
    assert judge(0.6, 100, 0.9, None, None, 0, 1.0, cfg, n_distinct=5) == ("built", None)
    assert judge(0.6, 100, 0.9, None, None, 0, 1.0, cfg) == ("built", None)


def test_reason_reaches_the_csv_and_the_pset(scene: dict) -> None:
    from bim_align.progress.ifc_progress import pset_values
    from bim_align.progress.records import CSV_COLUMNS, csv_row

    bed = scene["new"]["Bed"]
    row = csv_row(bed)
    assert tuple(row) == CSV_COLUMNS
    assert row["reason"] == "indistinct" and row["distinct_fraction"] == 0.0
    assert pset_values(bed, "2026-01-01")["StatusReason"] == "indistinct"
    assert "StatusReason" not in pset_values(scene["new"]["Block"], "2026-01-01")
