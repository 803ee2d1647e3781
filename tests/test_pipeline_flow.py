"""The survey flow runs the stage table: --rerun-from recomputes, --end-with stops, run.json says what did not run."""

from __future__ import annotations

import pytest
from test_flow_survey import _bim, _Counting, _photos

import bim_align.io.images as images_mod
from bim_align.pipeline import STAGE_NAMES
from bim_align.run_folder import RunFolder


@pytest.mark.usefixtures("prefect_harness")
def test_rerun_from_recomputes_a_cached_stage_and_end_with_names_the_rest(tmp_path, monkeypatch) -> None:
    from flows.survey import survey_flow

    photos, bim, out = _photos(tmp_path / "photos"), _bim(tmp_path / "bim.obj"), tmp_path / "run"
    counter = _Counting(images_mod.scan_survey)
    monkeypatch.setattr(images_mod, "scan_survey", counter)
    kw = {
        "images": str(photos),
        "bim": [str(bim)],
        "out": str(out),
        "preset": "quick",
        "stop_after": "survey",
    }

    assert survey_flow(**kw)["stages"]["survey"]["status"] == "ok"
    assert survey_flow(**kw)["stages"]["survey"]["status"] == "cached" and counter.calls == 1
    r = survey_flow(**kw, rerun_from="survey")
    assert r["stages"]["survey"]["status"] == "ok" and counter.calls == 2  # computed again, not served
    log = RunFolder(out).read_log()
    assert log["service"]["rerun_from"] == "survey" and list(log["stages"]) == ["survey"]
    assert log["not_run"] == {name: "the run ends with survey" for name in STAGE_NAMES[1:]} == r["not_run"]
    # after a rerun, the cache serves the new result again
    assert survey_flow(**kw)["stages"]["survey"]["status"] == "cached" and counter.calls == 2


@pytest.mark.usefixtures("prefect_harness")
def test_unknown_stage_names_are_refused_before_any_work(tmp_path) -> None:
    from bim_align.errors import InputError
    from flows.survey import survey_flow

    with pytest.raises(InputError, match="rerun_from='init' is not a stage; choose one of survey, sfm"):
        survey_flow(
            images=str(_photos(tmp_path / "p", n=3, corrupt=False)),
            bim=[str(_bim(tmp_path / "b.obj"))],
            out=str(tmp_path / "run"),
            rerun_from="init",
        )
    assert not (tmp_path / "run" / "run.json").exists()
