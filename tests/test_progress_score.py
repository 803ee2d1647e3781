"""Status scoring against a generator's truth (what benchmarks/progress.py prints), on hand-made records."""

from __future__ import annotations

import pytest
from helpers.benchmarks import load_benchmark
from test_progress_support import IDS, records

from bim_align.progress.score import confusion_markdown, pooled, score_statuses


def _truth() -> dict[str, str]:
    # records(): Slab built, C1 built, C2 not_built, W1 deviating (4.2 cm), B1 not_visible
    return {
        IDS["Slab"]: "built",
        IDS["C1"]: "not_built",
        IDS["C2"]: "not_built",
        IDS["W1"]: "deviating",
        IDS["B1"]: "built",
    }


def test_confusion_and_rates_over_visible_elements() -> None:
    sc = score_statuses(records(), _truth(), {IDS["W1"]: 5.0})
    assert sc.confusion["built"]["built"] == 1 and sc.confusion["built"]["not_visible"] == 1
    assert sc.confusion["not_built"] == {
        "built": 1,
        "deviating": 0,
        "partial": 0,
        "not_built": 1,
        "not_visible": 0,
    }
    assert sc.confusion["deviating"]["deviating"] == 1
    assert sc.n_visible == 4 and sc.accuracy == pytest.approx(3 / 4)
    assert sc.not_built_precision == 1.0 and sc.not_built_recall == pytest.approx(0.5)
    # 4.2 cm fitted against 5.0 true: within max(1 cm, 30 %)
    assert (sc.n_displaced, sc.deviation_recovered, sc.deviation_errors_cm) == (1, 1, [0.8])
    assert score_statuses(records(), _truth(), {IDS["W1"]: 2.0}).deviation_recovered == 0  # 2.2 cm off
    md = confusion_markdown(sc, "site")
    assert "| not_built | 1 | 0 | 0 | 1 | 0 |" in md


def test_pooled_sums_matrices_and_unknown_truth_is_refused() -> None:
    a = score_statuses(records(), _truth())
    both = pooled([a, a])
    assert both.confusion["not_built"]["built"] == 2 and both.n_visible == 8
    assert both.accuracy == pytest.approx(a.accuracy) and both.not_built_recall == pytest.approx(0.5)
    with pytest.raises(ValueError, match="partial"):
        score_statuses(records(), {IDS["C1"]: "partial"})
    missing = score_statuses(records(), {**_truth(), "GONE": "built"})
    assert missing.missing == ["GONE"] and missing.n_elements == 5


def test_benchmark_reads_the_zoo_truth() -> None:
    bench = load_benchmark("progress")
    truth, offsets = bench.site_truth(
        {
            "bim_element_roles": {"a": "structure", "b": "unbuilt", "c": "structure"},
            "bim_not_on_site": ["b"],
            "bim_displaced": {"c": [0.03, 0.0, 0.04]},
        }
    )
    assert truth == {"a": "built", "b": "not_built", "c": "deviating"}
    assert offsets == {"c": pytest.approx(5.0)}
    with pytest.raises(SystemExit):
        bench.site_truth({})


def test_benchmark_reads_the_zoo_displacement_records() -> None:
    # The zoo's own record (zoo_displace.displaced_json): vector and magnitude in cm.
    from bim_align.synthetic.zoo import make_zoo_site, zoo_site
    from bim_align.synthetic.zoo_displace import displaced_json

    zs = make_zoo_site(zoo_site(3), displace=2)
    rec = displaced_json(zs.building, zs.displaced)
    roles = {e.element.id: e.role for e in zs.building.elements if e.in_bim}
    truth, offsets = load_benchmark("progress").site_truth(
        {"bim_element_roles": roles, "bim_not_on_site": [], "bim_displaced": rec}
    )
    assert sorted(i for i, t in truth.items() if t == "deviating") == sorted(rec)
    true = {zs.building.elements[d.index].element.id: d.magnitude_cm for d in zs.displaced}
    assert offsets == {i: pytest.approx(m, abs=1e-3) for i, m in true.items()}
