"""Issue 17's IFC round trip at a small size: a corner of the Schependomlaan ground-floor walls rendered
as a site with two of its walls (every block of them) left out, SfM + dense + building, progress under the true alignment, and
progress.ifc reopened with ifcopenshell (``benchmarks/ifc_roundtrip.py``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from helpers.benchmarks import load_benchmark

XELLA = Path("ifc") / "schependomlaan" / "XELLA-Begane grond.ifc"


@pytest.mark.slow
def test_progress_ifc_of_a_schependomlaan_survey(shared_data: Path, tmp_path: Path) -> None:
    bench = load_benchmark("ifc_roundtrip")
    out = tmp_path / "result.json"
    box = ["0", "0", "-1000", "11000", "11000", "4000"]  # mm: the block's south-west quarter
    rc = bench.main(
        ["--bim", str(shared_data / XELLA), "--remove-walls", "2", "--box", *box]
        + ["--work", str(tmp_path / "work"), "--json", str(out)]
    )
    res = json.loads(out.read_text())["oracle"]
    site = json.loads((tmp_path / "work" / "schependomlaan" / "survey" / "site.json").read_text())
    n_site = site["building"]["n_elements"]
    # Every element of the reopened model carries the set; those outside the box were not assessed.
    # (787: 749 blocks and a lintel with geometry, and the 37 walls the blocks make up.)
    assert res["ifc_elements"] == 787 and res["without_pset"] == []
    assert res["assessed"] == n_site
    assert not set(res["not_assessed"]) & set(site["bim_element_roles"])
    assert res["status_differs"] == [] and res["not_in_ifc"] == []
    # Every removed element the survey saw is not_built, and the survey saw most of them.
    removed = res["removed"]
    assert len(site["bim_removed_assemblies"]) == 2
    assert sorted(removed) == sorted(p for parts in site["bim_removed_assemblies"].values() for p in parts)
    seen = {g: r for g, r in removed.items() if r["ifc_status"] != "not_visible"}
    assert len(seen) >= 0.5 * len(removed), removed
    assert all(r["ifc_status"] == "not_built" for r in seen.values()), removed
    # And the standing walls are mostly found built (not a run that calls everything not_built).
    conf = res["score"]["confusion"]["built"]
    assert conf["built"] >= 0.8 * (sum(conf.values()) - conf["not_visible"]), conf
    assert rc == 0
