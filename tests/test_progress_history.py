"""Progress over time: per survey the counts per status and the elements whose status changed (fast)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_progress_support import records

from bim_align.progress.history import status_changes
from bim_align.progress.records import write_elements_json
from bim_align.progress.status import ElementProgress
from bim_align.sites import (
    FAILED_MARKER,
    changes_table_rows,
    load_registry,
    mark_processed,
    progress_table_rows,
    summarize_site,
    summary_markdown,
    write_site_summary,
)


def _with(recs: list[ElementProgress], **status: str) -> list[ElementProgress]:
    return [r.model_copy(update={"status": status[r.name]}) if r.name in status else r for r in recs]


def _registry(tmp: Path) -> Path:
    (tmp / "models").mkdir()
    (tmp / "models" / "a.obj").write_text("v 0 0 0\n")
    f = tmp / "sites.yaml"
    f.write_text(
        "runs_root: runs\nsites:\n  tower-a:\n    bim: models/a.obj\n    survey_root: uploads/tower-a\n"
    )
    return f


def _survey(reg, name: str, recs: list[ElementProgress], date: str, processed: bool = True) -> None:
    d = reg.run_dir("tower-a", name)
    (d / "progress").mkdir(parents=True)
    write_elements_json(d / "progress" / "elements.json", recs, {"survey_date": date})
    if processed:
        mark_processed(d, {})
    else:
        (d / FAILED_MARKER).write_text("{}")


@pytest.fixture
def site(tmp_path: Path):
    reg = load_registry(_registry(tmp_path))
    first = _with(records(), W1="not_built")  # C2 not built, W1 not built yet
    _survey(reg, "2026-11-01", first, "2026-11-01")
    # A failed run in between is no reference, whatever it says.
    _survey(
        reg, "2026-11-15", _with(records(), Slab="not_built", C1="not_built"), "2026-11-15", processed=False
    )
    second = _with(records(), C2="built", W1="built", B1="built")
    second.append(
        ElementProgress(
            id="GUID99",
            name="C3",
            storey="Level 1",
            status="not_built",
            visible_fraction=0.5,
            supported_fraction=0.0,
        )
    )
    _survey(reg, "2026-12-01", [r for r in second if r.name != "Slab"], "2026-12-01")
    return reg


def test_status_changes_between_two_surveys() -> None:
    before = _with(records(), W1="not_built")
    after = _with(records(), W1="built", C2="partial")[1:]  # the slab left the BIM
    ch = {c.name: (c.before, c.after) for c in status_changes(before, after)}
    assert ch == {"W1": ("not_built", "built"), "C2": ("not_built", "partial"), "Slab": ("built", None)}
    assert status_changes(before, before) == []


def test_site_summary_lists_counts_and_changed_elements(site) -> None:
    rows = summarize_site(site, "tower-a")
    assert [(r.survey, r.status) for r in rows] == [
        ("2026-11-01", "processed"),
        ("2026-11-15", "failed"),
        ("2026-12-01", "processed"),
    ]
    first, failed, second = rows
    assert first.progress == {"built": 2, "deviating": 0, "partial": 0, "not_built": 2, "not_visible": 1}
    assert first.compared_with is None and first.changed == []
    assert failed.compared_with == "2026-11-01"
    assert second.compared_with == "2026-11-01"  # not the failed run
    assert second.survey_date == "2026-12-01"
    assert second.progress == {"built": 4, "deviating": 0, "partial": 0, "not_built": 1, "not_visible": 0}
    got = {c.id: (c.name, c.before, c.after) for c in second.changed}
    assert got == {
        "GUID02": ("C2", "not_built", "built"),
        "GUID03": ("W1", "not_built", "built"),
        "GUID04": ("B1", "not_visible", "built"),
        "GUID99": ("C3", None, "not_built"),
        "GUID00": ("Slab", "built", None),
    }

    md = summary_markdown("tower-a", rows)
    assert "| built | deviating | partial | not_built | not_visible | changed |" in md
    assert "| 2 | 0 | 0 | 2 | 1 | - |" in md and "| 4 | 0 | 0 | 1 | 0 | 5 |" in md
    section = md.split("## 2026-12-01: 5 element(s) changed since 2026-11-01")[1]
    assert "| W1 | GUID03 | Level 1 | not_built | built |" in section
    assert "| C3 | GUID99 | Level 1 | (not in the BIM) | not_built |" in section
    path = write_site_summary(site, "tower-a")
    saved = json.loads((path.parent / "summary.json").read_text())
    assert {c["id"] for c in saved[2]["changed"]} == set(got) and saved[0]["changed"] == []


def test_table_rows_for_the_site_artifacts(site) -> None:
    rows = summarize_site(site, "tower-a")
    counts = progress_table_rows(rows)
    assert [(r["survey"], r["built"], r["not_built"], r["changed"]) for r in counts] == [
        ("2026-11-01", 2, 2, None),
        ("2026-11-15", 0, 3, 3),
        ("2026-12-01", 4, 1, 5),
    ]
    changes = changes_table_rows(rows)
    assert len({tuple(sorted(r)) for r in changes}) == 1  # one set of columns in every row
    assert {(r["survey"], r["element"], r["after"]) for r in changes if r["survey"] == "2026-12-01"} >= {
        ("2026-12-01", "W1", "built"),
        ("2026-12-01", "C2", "built"),
    }


def test_publish_site_progress_creates_the_two_tables(site, monkeypatch: pytest.MonkeyPatch) -> None:
    from flows import history

    made: dict[str, list] = {}

    def fake_table(table, key, description):
        made[key] = table
        return f"id-{key}"

    monkeypatch.setattr(history, "create_table_artifact", fake_table)
    ids = history.publish_site_progress("tower-a", summarize_site(site, "tower-a"))
    assert ids == {"progress": "id-tower-a-progress", "changes": "id-tower-a-progress-changes"}
    assert len(made["tower-a-progress"]) == 3 and len(made["tower-a-progress-changes"]) == 3 + 5
    assert history.publish_site_progress("tower-a", []) == {}


def test_a_survey_under_a_low_confidence_alignment_is_never_the_reference(tmp_path: Path) -> None:
    reg = load_registry(_registry(tmp_path))
    _survey(reg, "2026-11-01", _with(records(), W1="not_built"), "2026-11-01")
    d = reg.run_dir("tower-a", "2026-11-15")
    (d / "progress").mkdir(parents=True)
    low = {"level": "low", "reasons": ["margin"], "statuses_provisional": True}
    everything_lost = [r.model_copy(update={"status": "not_built"}) for r in records()]
    write_elements_json(
        d / "progress" / "elements.json",
        everything_lost,
        {"survey_date": "2026-11-15", "alignment_confidence": low},
    )
    mark_processed(d, {})
    _survey(reg, "2026-12-01", _with(records(), W1="built"), "2026-12-01")
    first, provisional, last = summarize_site(reg, "tower-a")
    assert provisional.progress_provisional and not first.progress_provisional
    assert provisional.compared_with == "2026-11-01"
    assert last.compared_with == "2026-11-01"  # not the provisional survey in between
    assert {c.name: (c.before, c.after) for c in last.changed} == {"W1": ("not_built", "built")}
    assert "Provisional: this survey's alignment confidence is low" in summary_markdown(
        "tower-a", [first, provisional, last]
    )
