"""Report: sections from a run folder with known numbers, partial runs, plots, relative links."""

from __future__ import annotations

import json
import re
import shutil

import pytest
from helpers.benchmarks import load_benchmark
from test_report_support import fixture_metrics, make_box_run

from bim_align.evaluate import plots
from bim_align.evaluate.report import write_report


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    d = make_box_run(tmp_path_factory.mktemp("report"))
    metrics = fixture_metrics(d)
    d["run"].metrics_json.write_text(json.dumps(metrics))
    art = write_report(d["run"].root)
    return d, metrics, art


def _table_row(md: str, first_cell: str, section: str | None = None) -> list[str]:
    if section is not None:
        md = md.split(f"## {section}")[1].split("\n## ")[0]
    for line in md.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells and cells[0] == first_cell:
            return cells
    raise AssertionError(f"no table row {first_cell!r} in report.md")


def test_report_has_table1_with_the_runs_numbers(reported):
    d, metrics, art = reported
    md = d["run"].report_md.read_text()
    assert art.summary["missing"] == []
    for stage, title in (
        ("init", "Ours (initial alignment)"),
        ("coarse", "Ours (coarse alignment)"),
        ("fine", "Ours (fine alignment)"),
    ):
        row = _table_row(md, title)
        m = metrics["stages"][stage]
        got = [float(x) for x in row[1:7]]
        want = [
            m["rmse_px"]["mean"],
            m["rmse_px"]["median"],
            m["rmse_px"]["p95"],
            m["rmse_cm"]["mean"],
            m["rmse_cm"]["median"],
            m["rmse_cm"]["p95"],
        ]
        assert got == pytest.approx(want, rel=5e-3, abs=6e-3)
    # The fixture's fine stage is exact and its init is far off: the table must show that ordering.
    assert float(_table_row(md, "Ours (fine alignment)")[1]) < 0.01
    assert float(_table_row(md, "Ours (initial alignment)")[1]) > 20
    # SfM statistics and the 24 candidates, best first, the chosen one marked.
    assert _table_row(md, "8", "Structure from motion")[:3] == ["8", "8", "500"]
    ranks = [_table_row(md, str(i), "Initial alignment") for i in range(1, 25)]
    scores = [float(r[2]) for r in ranks]
    assert scores == sorted(scores, reverse=True) and ranks[0][-1] == "yes"
    assert _table_row(md, "total")[2] == "24.60"  # 0.1 + 12.5 + 3 + 4 + 5 from run.json
    # Each stage against the oracle: the fixture's fine stage is the ground truth itself.
    assert _table_row(md, "fine", "Alignment")[-1] == "0 deg, x1.0000, 0"
    assert _table_row(md, "init", "Alignment")[-1].startswith("12 deg, x1.1500")


def test_report_files_and_relative_links(reported):
    d, _, art = reported
    root = d["run"].root
    page = d["run"].report_html.read_text()
    srcs = re.findall(r'<img[^>]* src="([^"]+)"', page)
    embedded = [s for s in srcs if s.startswith("data:image/png;base64,")]
    linked = [s for s in srcs if not s.startswith("data:")]
    assert len(embedded) == 4  # candidates, stage times, history, error histograms
    assert len(linked) == 1 + 4 * 8  # contact sheet + (3 stages + the oracle from metrics.json) x 8 views
    for s in linked:
        assert not s.startswith("/") and (root / s).is_file(), s
    for key in ("report_md", "report_html", "contact_sheet", "aligned_bim_ply"):
        assert art.path(key).is_file()
    md = d["run"].report_md.read_text()
    for s in re.findall(r"\]\(([^)]+)\)", md):
        assert (root / s).is_file(), s
    assert len(art.overlays) == 32


def test_partial_run_says_what_is_missing(tmp_path, reported):
    d, _, _ = reported
    part = tmp_path / "partial"
    part.mkdir()
    shutil.copy(d["run"].survey_json, part / "survey.json")
    shutil.copytree(d["run"].sfm_dir, part / "sfm")
    log = json.loads(d["run"].run_json.read_text())
    log["stages"]["init"] = {
        "status": "failed",
        "wall_s": 1.0,
        "error": "InputError: building cloud is empty",
    }
    (part / "run.json").write_text(json.dumps(log))
    art = write_report(part)
    missing = " ".join(art.summary["missing"])
    for what in ("alignment.json", "metrics.json", "overlays", "stage 'init' failed", "history"):
        assert what in missing, what
    md = (part / "report.md").read_text()
    assert "alignment.json missing" in md and "InputError: building cloud is empty" in md
    assert (part / "report.html").is_file() and not (part / "overlays").exists()


def test_history_plot_reads_the_trainers_keys():
    # The trainer records log_s, angle_deg and a translation vector t per step.
    hist = {
        "step": [0, 10, 20],
        "loss": [1.0, 0.5, 0.2],
        "log_s": [0.0, -0.01, -0.02],
        "angle_deg": [3.0, 1.0, 0.2],
        "t": [[0, 0, 1.0], [0, 0, 0.5], [0, 0, 0.1]],
        "q": [[1, 0, 0, 0]] * 3,
    }
    assert plots.history_keys_present(hist) == ["loss", "log_scale", "rot_deg", "trans"]
    png = plots.history_figure({"coarse": hist})
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert plots.history_figure({}) is None and plots.history_figure({"coarse": {"step": [1]}}) is None
    assert plots.candidates_figure([]) is None and plots.stage_times_figure({}) is None
    assert plots.error_histograms_figure({"fine": {"px": {}, "cm": {}}}) is None


def test_benchmark_table_formats_mean_and_std():
    bench = load_benchmark("accuracy")
    table1, table_px = bench.table1, bench.table_px

    def m(px: float, cm: float) -> dict:
        return {
            "rmse_px": {"mean": px, "median": px / 2, "p95": px * 2},
            "rmse_cm": {"mean": cm, "median": cm, "p95": cm},
        }

    md = table1(
        {"init": [m(300.0, 1000.0)], "coarse": [m(2.0, 10.0), m(4.0, 30.0)], "fine": [m(1.0, 5.0)]}, "T"
    )
    rows = {r.split("|")[1].strip(): [c.strip() for c in r.split("|")[2:-1]] for r in md.splitlines()[4:]}
    assert rows["Ours (initial alignment)"] == [
        "300.00",
        "150.00",
        "600.00",
        "1000.00",
        "1000.00",
        "1000.00",
        "1",
    ]
    assert rows["Ours (coarse alignment)"][:4] == [
        "3.00 ± 1.41",
        "1.50 ± 0.71",
        "6.00 ± 2.83",
        "20.00 ± 14.14",
    ]
    assert (
        rows["Ours (fine alignment)"][0] == "1.00"
        and rows["Manual baseline (30 pairs, 2 cm noise)"][0] == "N/A"
    )
    k = table_px({"K = 1": [], "K = 4": [m(5.0, 0.0)]}, "K", "T2")
    assert "| K = 1 | N/A | N/A | N/A | 0 |" in k and "| K = 4 | 5.00 | 2.50 | 10.00 | 1 |" in k


def test_candidate_table_has_one_chosen_column_and_a_damaged_matrix_is_reported(tmp_path, reported):
    d, _, _ = reported
    part = tmp_path / "cands"
    part.mkdir()
    for name in ("survey.json", "run.json"):
        shutil.copy(d["run"].root / name, part / name)
    align = json.loads(d["run"].alignment_json.read_text())
    for c in align["init_candidates"]:
        c["chosen"] = c["rotation_index"] == 5  # the initial stage marks its pick like this
    align["bim_to_sfm"] = [[1.0, 2.0], [3.0]]
    (part / "alignment.json").write_text(json.dumps(align))
    art = write_report(part, overlays=False)
    header = next(line for line in (part / "report.md").read_text().splitlines() if line.startswith("| rank"))
    assert header.count("chosen") == 1, header
    assert _table_row((part / "report.md").read_text(), "1")[-1] == ""  # 5 is not the best-scored candidate
    assert any("not a finite 4x4 matrix" in m for m in art.summary["missing"])
