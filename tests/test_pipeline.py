"""The one stage table (bim_align.pipeline): the flow's tasks, the benchmark and the CLI agree with it."""

from __future__ import annotations

import ast
import inspect
import io
import re
from pathlib import Path

import pytest

from bim_align import pipeline as P
from bim_align.config import resolve_config
from bim_align.errors import InputError
from bim_align.run_folder import RunFolder

ROOT = Path(__file__).resolve().parents[1]


def _params(fn) -> set[str]:
    return set(inspect.signature(fn).parameters)


def _resolve(target: str):
    module, _, name = target.partition(":")
    return getattr(__import__(module, fromlist=[name]), name)


def test_each_stage_name_appears_once_and_the_flow_uses_the_table() -> None:
    import flows.survey as flow

    assert len(P.STAGE_NAMES) == len(set(P.STAGE_NAMES)) == len(P.STAGES)
    assert flow.STAGE_ORDER is P.STAGE_NAMES
    assert flow.DEFAULT_TIMEOUTS_S is P.DEFAULT_TIMEOUTS_S and flow.ISOLATED is P.ISOLATED
    assert P.ISOLATED == {"sfm", "dense", "coarse-alignment", "fine-alignment"}
    # every slot a stage needs is provided by an earlier stage
    provided: set[str] = set()
    for s in P.STAGES:
        assert set(s.needs()) <= provided, (s.name, set(s.needs()) - provided)
        provided.add(s.provides)


@pytest.mark.parametrize("s", [*P.STAGES, P.SURVEY_FROM_MCAP], ids=lambda s: s.task_name)
def test_each_stage_function_and_task_take_the_inputs_the_table_binds(s: P.Stage) -> None:
    """Derived, not repeated: the library function accepts every bound input, and the flow's task for the
    stage (and a mapped stage's batch and merge tasks) takes the same parameters."""
    import tasks.stages as T

    inputs = {p for p, _ in s.inputs}
    assert inputs <= _params(_resolve(s.target)), s.target
    if s.mapped:
        assert inputs | {"names"} <= _params(_resolve(s.batch_target))
        assert inputs | {"names"} <= _params(T.TASKS[f"{s.name}-batch"].fn)
        assert {p for p, _ in s.merge_inputs} | {"batches"} <= _params(T.TASKS[s.name].fn)
    else:
        assert inputs | set(s.task_only) <= _params(T.TASKS[s.task_name].fn)


def test_the_benchmark_runs_stages_through_the_table_by_their_names() -> None:
    """benchmarks/accuracy.py names only table stages and imports no stage function itself."""
    tree = ast.parse((ROOT / "benchmarks" / "accuracy.py").read_text())
    named: set[str] = set()
    for node in ast.walk(tree):
        called = (
            getattr(node.func, "id", None) or getattr(node.func, "attr", None)
            if isinstance(node, ast.Call)
            else None
        )
        if called in ("staged", "step", "run_stage"):
            first = node.args[0] if node.args else None
            if isinstance(first, ast.Constant) and isinstance(first.value, str):
                named.add(first.value)
        if (
            isinstance(node, ast.Call)
            and getattr(node.func, "id", None) == "timer"
            and len(node.args) > 2
            and getattr(node.args[1], "id", None) == "run_stage"
            and isinstance(node.args[2], ast.Constant)
        ):
            named.add(node.args[2].value)
    assert named and named <= set(P.STAGE_NAMES), named - set(P.STAGE_NAMES)
    assert {"survey", "sfm", "initial-alignment", "coarse-alignment", "fine-alignment", "metrics"} <= named
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
    functions = {t.partition(":")[2] for s in P.STAGES for t in (s.target, s.batch_target) if t}
    assert not imported & functions, imported & functions


def test_the_cli_offers_the_table_stages(capsys) -> None:
    from bim_align.cli import build_parser

    for command in ("run", "demo"):
        sub = build_parser()._subparsers._group_actions[0].choices[command]
        opts = {a.dest: a for a in sub._actions}
        assert tuple(opts["rerun_from"].choices) == P.STAGE_NAMES == tuple(opts["end_with"].choices)


def test_icp_section_reaches_the_coarse_and_fine_tasks_and_run_stage(monkeypatch) -> None:
    """The ICP polish uses the configured IcpConfig: a changed ``icp`` field changes what the coarse
    (and fine) task passes to its library function, and what run_stage passes."""
    import tasks.stages as T
    from bim_align.align import refine

    calls: list[tuple[str, dict]] = []
    monkeypatch.setattr(T, "_call", lambda target, **kw: calls.append((target, kw)) or "art")
    monkeypatch.setattr(T, "progress_reporter", lambda *a, **k: None)
    slots = {k: object() for k in ("survey", "recon", "bim", "alignment", "priors")}
    seen = []
    for iters in (7, 31):
        cfg = resolve_config("quick", None, {"icp": {"max_iterations": iters}})
        ctx = {"run": RunFolder("/nonexistent"), "device": "cpu", "backend": "auto", "artifact_key": None}
        for name in ("coarse-alignment", "fine-alignment"):
            s = P.stage(name)
            T.TASKS[name].fn(**P.bind(s, slots, cfg, ctx), **{k: ctx[k] for k in s.task_only})
            target, kw = calls[-1]
            assert (
                target == s.target
                and kw["icp_cfg"] == cfg.icp
                and kw["cfg"] == getattr(cfg, name.split("-")[0])
            )
            seen.append(kw["icp_cfg"].max_iterations)
    assert seen == [7, 7, 31, 31]

    got = {}
    monkeypatch.setattr(refine, "run_coarse", lambda **kw: got.update(kw) or "coarse art")
    cfg = resolve_config("quick", None, {"icp": {"max_iterations": 13}})
    assert (
        P.run_stage("coarse-alignment", slots, cfg, RunFolder("/nonexistent"), device="cpu") == "coarse art"
    )
    assert got["icp_cfg"].max_iterations == 13 and got["device"] == "cpu" and "backend" not in got


def test_run_stage_refuses_a_missing_input_naming_it() -> None:
    cfg = resolve_config("quick")
    with pytest.raises(InputError, match="needs recon"):
        P.run_stage("dense", {"survey": object()}, cfg, RunFolder("/nonexistent"))
    with pytest.raises(InputError, match="not a stage; choose one of survey, sfm"):
        P.stage("init")


def test_not_run_reasons_say_why() -> None:
    cfg = resolve_config("quick", None, {"icp": {"enabled": False}})
    slots = {k: object() for k in ("bim", "building", "alignment")}
    assert P.not_run_reason(P.stage("icp"), slots, cfg, {}) == "cfg.icp.enabled is false"
    assert (
        P.not_run_reason(P.stage("metrics"), slots, cfg, {"correspondences": None})
        == "correspondences is not set"
    )
    assert P.not_run_reason(P.stage("metrics"), slots, cfg, {"correspondences": Path("c.json")}) is None
    assert "no building" in P.not_run_reason(P.stage("progress"), {"bim": 1, "alignment": 1}, cfg, {})
    # report's metrics and progress are optional inputs: passed as None, not required
    assert P.not_run_reason(P.stage("report"), {"alignment": 1}, cfg, {}) is None
    assert P.bind(P.stage("report"), {"alignment": 1}, cfg, {"run": "r"}) == {
        "run": "r",
        "alignment": 1,
        "metrics": None,
        "progress": None,
    }
    assert P.stages_from("fine-alignment") == (
        "fine-alignment",
        "aligned-bim",
        "progress",
        "metrics",
        "report",
    )
    assert [s.name for s in P.STAGES if s.optional] == ["progress", "metrics"]


def test_plain_display_prints_one_line_per_stage_and_quarter_steps() -> None:
    from bim_align.console import PlainDisplay, RichDisplay, display_for

    out = io.StringIO()
    d = display_for(out)
    assert isinstance(d, PlainDisplay)
    d.plan(["survey", "sfm", "icp"])
    d.stage_done("survey", "cached", 0.2)
    d.stage_not_run("icp", "cfg.icp.enabled is false")
    for step in range(101):
        d.step("sfm", step, 100, {"loss": 0.5})
    d.stage_done("sfm", "ok", 125.0)
    lines = out.getvalue().splitlines()
    assert lines[0] == "[ 1/3] survey: cached in 0.2 s"
    assert "icp: not run (cfg.icp.enabled is false)" in lines[1]
    assert [ln.strip() for ln in lines[2:5]] == [
        "sfm: step 25/100, loss 0.5",
        "sfm: step 50/100, loss 0.5",
        "sfm: step 75/100, loss 0.5",
    ]
    assert lines[5] == "[ 2/2] sfm: ok in 2 min 05 s" and len(lines) == 6

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    tty = Tty()
    rich = display_for(tty)
    assert isinstance(rich, RichDisplay)
    rich.plan(["coarse-alignment", "report"])
    rich.stage_not_run("icp", "cfg.icp.enabled is false")  # not planned: the total stays
    assert rich.progress.tasks[0].total == 2
    rich.stage_not_run("report", "the run ends with coarse-alignment")
    assert rich.progress.tasks[0].total == 1
    rich.step("coarse-alignment", 5, 10, {"loss": 1.0})
    rich.stage_done("coarse-alignment", "ok", 3.0)
    rich.close()
    shown = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", tty.getvalue())
    assert "coarse-alignment: ok in 3.0 s" in shown and "1/1" in shown
