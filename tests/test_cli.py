"""The command line: --version, --set overrides, the end-of-run summary, serve without a registry, log.txt."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import warnings
from importlib.metadata import version
from pathlib import Path

import pytest
import yaml

import bim_align
import flows.survey  # imported here, not under capsys: Prefect's console handlers would keep the captured stream
from bim_align import cli
from bim_align.config import resolve_config
from bim_align.logs import LOG_FILE_ENV, LOG_NAME, RunLogHandler, run_logging
from bim_align.run_summary import final_error, summary_lines
from bim_align.sites import load_registry

REPO = Path(__file__).resolve().parents[1]


def test_version_is_the_installed_package_version(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out.strip()
    assert out == f"bim-align {bim_align.__version__}" == f"bim-align {version('bim-align')}"


def test_set_items_become_nested_typed_overrides():
    over = cli.parse_sets(
        [
            "fine.iterations=3000",
            "coarse.icp_polish=false",
            "bim.units=mm",
            "bim.exclude_ids=[2O2Fr$t4X7Zf8NOew3FLOH, abc]",
            "seed=7",
            "fine.lr_start=1e-3",
            "bim.up_axis=null",
        ]
    )
    assert over == {
        "fine": {"iterations": 3000, "lr_start": 1e-3},
        "coarse": {"icp_polish": False},
        "bim": {"units": "mm", "exclude_ids": ["2O2Fr$t4X7Zf8NOew3FLOH", "abc"], "up_axis": None},
        "seed": 7,
    }
    assert cli.parse_sets([]) == {}


@pytest.mark.parametrize(
    "item", ["fine.iterations", "=3", "fine..iterations=3", ".x=1", "fine.iterations=[1,"]
)
def test_malformed_set_is_a_usage_error_naming_it(item):
    with pytest.raises(cli.UsageError, match="--set"):
        cli.parse_sets([item])


def test_set_wins_over_the_config_file(tmp_path):
    conf = tmp_path / "c.yaml"
    conf.write_text(yaml.safe_dump({"fine": {"iterations": 3000}, "bim": {"units": "cm"}}))
    args = cli.build_parser().parse_args(["demo", "--config", str(conf), "--set", "fine.iterations=40"])
    over = cli._overrides(args)
    assert over == {"fine": {"iterations": 40}, "bim": {"units": "cm"}}
    cfg = resolve_config("quick", conf, cli.parse_sets(args.sets))
    assert cfg.fine.iterations == 40 and cfg.bim.units == "cm"


@pytest.mark.parametrize(
    "item, expected",
    [
        ("fine.iterations", "--set 'fine.iterations': expected SECTION.FIELD=VALUE"),
        ("synth.n_images=-3", "synth.n_images: Input should be greater than or equal to 4 (got -3)"),
        ("synth.bogus=1", "synth.bogus: is not a setting here (misspelt?)"),
    ],
)
def test_bad_set_is_one_line_and_exit_2_before_anything_runs(tmp_path, capsys, item, expected):
    out = tmp_path / "synth"
    assert cli.main(["synth", "--out", str(out), "--set", item]) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bim-align synth: error: ") and expected in err[0], err
    assert not out.exists()


def test_run_with_a_bad_set_stops_before_prefect(tmp_path):
    """The --set values are validated with the preset before the run touches --out or imports Prefect."""
    code = (
        "import sys; from bim_align.cli import main; rc = main(sys.argv[1:]); "
        "print('PREFECT', 'prefect' in sys.modules); sys.exit(rc)"
    )
    (tmp_path / "imgs").mkdir()
    out = tmp_path / "out"
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            code,
            "run",
            "--images",
            str(tmp_path / "imgs"),
            "--bim",
            "x.obj",
            "--out",
            str(out),
            "--set",
            "fine.iterations=many",
        ],
        check=False,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 2, r.stderr
    assert r.stdout.strip() == "PREFECT False"
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bim-align run: error: fine.iterations:"), err
    assert not out.exists()


def test_serve_without_a_registry_prints_one_to_copy(tmp_path, capsys):
    missing = tmp_path / "sites.yaml"
    assert cli.main(["serve", "--sites", str(missing)]) == cli.EXIT_USAGE
    err = capsys.readouterr().err
    first, example = err.split("\n", 1)
    assert first == (
        f"bim-align serve: error: no site registry at {missing}; write one like this (or pass --sites FILE):"
    )
    missing.write_text(example)  # the example is a registry the service accepts as it is
    reg = load_registry(missing)
    site = reg.site("tower-a")
    assert [Path(b) for b in site.bim] == [tmp_path / "models" / "tower-a.ifc"] and site.preset == "default"
    assert Path(site.survey_root) == tmp_path / "uploads" / "tower-a"


def _write_run(root: Path, status: str = "needs_review") -> Path:
    root.mkdir(parents=True)
    (root / "run.json").write_text(
        json.dumps(
            {
                "status": status,
                "stages": {
                    "survey": {"status": "ok", "wall_s": 0.04},
                    "sfm": {"status": "cached", "wall_s": 18.3},
                    "fine-alignment": {"status": "ok", "wall_s": 754.0},
                },
            }
        )
    )
    (root / "alignment.json").write_text(
        json.dumps(
            {
                "confidence": {
                    "level": "low",
                    "score": 0.52,
                    "reasons": ["support 0.21 below 0.25", "margin 0.02"],
                }
            }
        )
    )
    (root / "metrics.json").write_text(
        json.dumps(
            {
                "stages": {
                    "init": {"rmse_px": {"mean": 5.4}, "rmse_cm": {"mean": 80.0}},
                    "fine": {"rmse_px": {"mean": 0.444}, "rmse_cm": {"mean": 21.17}},
                }
            }
        )
    )
    (root / "report.html").write_text("<html></html>")
    (root / LOG_NAME).write_text("")
    return root


def test_summary_table_names_stages_times_verdict_error_and_files(tmp_path):
    run = _write_run(tmp_path / "run")
    lines = summary_lines(run)
    assert lines[0].split() == ["stage", "status", "wall", "time"]
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines[1:5]}
    assert rows == {
        "survey": ["ok", "0.0", "s"],
        "sfm": ["cached", "18.3", "s"],
        "fine-alignment": ["ok", "12", "min", "34", "s"],
        "total": ["12", "min", "52", "s"],
    }
    text = "\n".join(lines)
    assert "status:      needs_review" in text
    assert "confidence:  low (score 0.52): support 0.21 below 0.25 (+1 more)" in text
    assert "final error: fine: 0.44 px, 21.2 cm" in text
    assert f"report:      {run / 'report.html'}" in text and f"log:         {run / LOG_NAME}" in text
    assert len(lines) < 20
    assert summary_lines(tmp_path / "nothing-here") == []


def test_final_error_falls_back_to_the_last_stage_measured():
    assert (
        final_error({"stages": {"init": {"rmse_px": {"mean": 5.4}}}})
        == "init: 5.40 px (2D/3D RMSE, mean over images)"
    )
    assert final_error({"stages": {}}) is None and final_error(None) is None


def test_run_log_waits_for_the_run_folder_then_keeps_every_line(tmp_path):
    run = tmp_path / "out"
    with run_logging(run) as handler:
        assert os.environ[LOG_FILE_ENV] == str(run.resolve() / LOG_NAME)
        logging.getLogger("bim_align.test").info("before the claim")
        assert not run.exists()  # nothing written before the run owns the folder
        run.mkdir()
        (run / "run.json").write_text("{}")
        logging.getLogger("prefect.task_runs").warning("after the claim")
        assert isinstance(handler, RunLogHandler)
    assert LOG_FILE_ENV not in os.environ
    text = (run / LOG_NAME).read_text()
    assert text.index("before the claim") < text.index("after the claim")
    logging.getLogger("bim_align.test").warning("after the command")
    assert "after the command" not in (run / LOG_NAME).read_text()


def test_tracebacks_go_to_the_log_file_and_only_the_message_to_the_console(tmp_path):
    run = tmp_path / "out"
    run.mkdir()
    (run / "run.json").write_text("{}")
    console = logging.StreamHandler(sys.stderr)
    root = logging.getLogger()
    root.addHandler(console)
    seen: list[logging.LogRecord] = []
    console.emit = seen.append  # what reaches the console, after its filters
    try:
        # after a Prefect test in the same session, Prefect's API handler warns about a record outside a
        # flow run: that warning is not what this test is about
        with warnings.catch_warnings(), run_logging(run):
            warnings.filterwarnings("ignore", message=".*without a flow run id", category=UserWarning)
            try:
                raise ValueError("the stage broke")
            except ValueError:
                logging.getLogger("prefect.flow_runs").exception("Encountered exception during execution")
            logging.getLogger("bim_align.align.trainer").info("step 10/250")  # library chatter: file only
    finally:
        root.removeHandler(console)
    assert [r.getMessage() for r in seen] == ["Encountered exception during execution"]
    assert seen[0].exc_info is None
    text = (run / LOG_NAME).read_text()
    assert "Traceback (most recent call last)" in text and "ValueError: the stage broke" in text
    assert "step 10/250" in text


def test_run_log_is_not_created_when_the_folder_was_never_claimed(tmp_path):
    with run_logging(tmp_path / "refused"):
        logging.getLogger("bim_align.test").warning("an early line")
    assert not (tmp_path / "refused").exists()


def test_stage_subprocess_output_and_glog_go_to_the_log_file(tmp_path):
    """What native code writes to fd 1/2 in a stage process (COLMAP's glog included) lands in log.txt."""
    log = tmp_path / LOG_NAME
    code = (
        "import sys\n"
        "sys.path.insert(0, 'tests')\n"
        "from tasks.runtime import run_isolated\n"
        "if __name__ == '__main__':\n"
        "    run_isolated('helpers.native:write_natively', 'native')\n"
        "    print('parent still on the console')\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        check=False,
        capture_output=True,
        text=True,
        timeout=180,
        cwd=REPO,
        env={**os.environ, LOG_FILE_ENV: str(log)},
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "parent still on the console"
    assert "native" not in r.stderr + r.stdout
    text = log.read_text()
    assert "native stderr" in text and "native stdout" in text and "native glog" in text


def test_a_finished_flow_command_ends_with_the_table_and_the_run_status(tmp_path, capsys):
    run = tmp_path / "run"

    def flow():
        _write_run(run, status="needs_review")
        logging.getLogger("prefect.task_runs").info("Finished in state Completed()")
        return {"status": "needs_review", "stages": {}}

    assert cli._flow_command("run", run, flow, as_json=False) == cli.EXIT_NEEDS_REVIEW
    out = capsys.readouterr().out
    assert out.splitlines()[0].split() == ["stage", "status", "wall", "time"] and "{" not in out
    assert "Finished in state Completed()" in (run / LOG_NAME).read_text()
    # the demo: a low-confidence result is not an error; --json prints the flow's result instead
    assert (
        cli._flow_command("demo", run, lambda: {"status": "needs_review"}, as_json=True, review_exit=False)
        == cli.EXIT_OK
    )
    assert json.loads(capsys.readouterr().out) == {"status": "needs_review"}


def test_a_failed_flow_command_shows_what_ran_then_one_error_line(tmp_path, capsys):
    run = tmp_path / "run"

    def flow():
        _write_run(run, status="failed")
        raise RuntimeError("the dense stage died\nwith a long native message")

    assert cli._flow_command("run", run, flow, as_json=False) == cli.EXIT_FAILED
    cap = capsys.readouterr()
    assert "status:      failed" in cap.out and "sfm" in cap.out
    err = cap.err.strip().splitlines()
    assert err == [
        (
            "bim-align run: error: the run failed: RuntimeError: the dense stage died "
            f"(see {run / 'run.json'} and {run / LOG_NAME})"
        )
    ]


def test_unknown_stage_is_a_usage_error_listing_the_stages(tmp_path, capsys):
    from bim_align.pipeline import STAGE_NAMES

    for option in ("--rerun-from", "--end-with"):
        with pytest.raises(SystemExit) as info:
            cli.main(["demo", "--out", str(tmp_path / "d"), option, "init"])
        assert info.value.code == cli.EXIT_USAGE
        err = capsys.readouterr().err
        assert f"{option}: invalid choice: 'init'" in err and all(f"'{n}'" in err for n in STAGE_NAMES), err
    assert not (tmp_path / "d").exists()


def test_end_with_before_rerun_from_is_refused(tmp_path, capsys):
    out = tmp_path / "d"
    assert (
        cli.main(["demo", "--out", str(out), "--rerun-from", "dense", "--end-with", "sfm"]) == cli.EXIT_USAGE
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        (
            "bim-align demo: error: --end-with sfm comes before --rerun-from dense: nothing would run "
            "again; give a later --end-with"
        )
    ]
    assert not out.exists()


def test_stage_options_reach_the_flow(tmp_path, monkeypatch, capsys):
    """--rerun-from / --end-with become the flow's rerun_from / stop_after; the display is installed while
    the flow runs (plain lines off a terminal) and removed after."""
    from bim_align.console import PlainDisplay, StageDisplay, current_display

    seen = {}

    def demo_flow(**kw):
        seen.update(kw, display=current_display())
        current_display().stage_done("survey", "ok", 1.0)
        return {"status": "ok"}

    monkeypatch.setattr(flows.survey, "demo_flow", demo_flow)
    out = tmp_path / "d"
    assert cli.main(["demo", "--out", str(out), "--rerun-from", "sfm", "--end-with", "dense"]) == cli.EXIT_OK
    assert seen["rerun_from"] == "sfm" and seen["stop_after"] == "dense"
    assert isinstance(seen["display"], PlainDisplay) and type(current_display()) is StageDisplay
    assert "[ 1] survey: ok in 1.0 s" in capsys.readouterr().out
    seen.clear()
    assert cli.main(["demo", "--out", str(out)]) == cli.EXIT_OK
    assert "rerun_from" not in seen and "stop_after" not in seen
