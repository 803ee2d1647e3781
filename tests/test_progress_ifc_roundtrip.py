"""Issue 17's IFC round trip at a small size: a corner of the Schependomlaan ground-floor walls rendered
as a site with two of its walls (every block of them) left out, SfM + dense + building, progress under the true alignment, and
progress.ifc reopened with ifcopenshell (``benchmarks/ifc_roundtrip.py``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from helpers.benchmarks import load_benchmark

XELLA = Path("ifc") / "schependomlaan" / "XELLA-Begane grond.ifc"


def clear_of_ground(site: dict, survey_dir: Path, tolerances_cm: dict) -> set[str]:
    """Ids of the elements whose bottom lies more than the support tolerance above the model's lowest point."""
    from bim_align.io.bim import read_bim_files
    from bim_align.io.config import BimConfig

    mesh = read_bim_files([survey_dir / site["bim_file"]], BimConfig.model_validate(site["bim_config"]))
    tol = tolerances_cm["support"] / site["alpha_cm_per_bim_unit"]
    ground = mesh.vertices[:, 2].min()
    out = set()
    for k, eid in enumerate(mesh.element_ids):
        if mesh.vertices[np.unique(mesh.faces[mesh.face_element == k]), 2].min() > ground + tol:
            out.add(eid)
    return out


@pytest.mark.slow
def test_progress_ifc_of_a_schependomlaan_survey(shared_data: Path, tmp_path: Path) -> None:
    bench = load_benchmark("ifc_roundtrip")
    out = tmp_path / "result.json"
    box = ["0", "0", "-1000", "11000", "11000", "4000"]  # mm: the block's south-west quarter
    bench.main(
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
    # The removed parts that stand clear of the ground: none may read as built (the silent failure), and
    # most read not_built. A wall's mortar bed and levelling course (3-10 cm tall, on the ground) lie
    # within the support tolerance of the ground itself: no survey tells them from it, so they are left
    # out here (issue 17's report lists them).
    removed = res["removed"]
    assert len(site["bim_removed_assemblies"]) == 2
    assert sorted(removed) == sorted(p for parts in site["bim_removed_assemblies"].values() for p in parts)
    clear = clear_of_ground(site, tmp_path / "work" / "schependomlaan" / "survey", res["tolerances_cm"])
    seen = {g: r for g, r in removed.items() if g in clear and r["ifc_status"] != "not_visible"}
    assert len(seen) >= 0.5 * len(removed), removed
    assert not [g for g, r in seen.items() if r["ifc_status"] == "built"], seen
    assert sum(r["ifc_status"] == "not_built" for r in seen.values()) >= 0.6 * len(seen), seen
    # And the standing walls are mostly found built (not a run that calls everything not_built).
    conf = res["score"]["confusion"]["built"]
    assert conf["built"] >= 0.8 * (sum(conf.values()) - conf["not_visible"]), conf
    assert res["score"]["not_built_precision"] >= 0.9
