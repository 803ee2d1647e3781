"""The ``bim-align`` command.

A thin wrapper: every subcommand calls a library function or a flow. This is the one module of
``bim_align`` that reaches ``flows/``, lazily, inside the commands that run a flow, so importing
the library never imports Prefect. ``run`` resolves the config, checks the output folder and
preflights every input before it imports Prefect, so a bad value or file is one line in a second
or two, not a traceback after the API started. While a flow runs, every log line (COLMAP's
included) goes to the run folder's ``log.txt`` (``bim_align.logs``) and the console shows stage
progress; the command ends with a short summary table (``bim_align.run_summary``), or the flow's
result as JSON with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bim_align import __version__
from bim_align.config import PRESET_NAMES, ConfigError
from bim_align.errors import BimAlignError, InputError
from bim_align.pipeline import STAGE_NAMES

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_NEEDS_REVIEW, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
RUN_EPILOG = """exit status:
  0    the run finished and its final alignment is confident (run.json status "ok")
  3    the run finished but needs review: the final alignment's confidence is low ("needs_review")
  1    the run failed ("failed": a stage failed) or an input was refused before any work
  2    usage or config error (arguments, an invalid config value, an --out folder that is not a run
       folder); nothing ran
  130  interrupted"""
SITES_EXAMPLE = """\
# sites.yaml (paths relative to this file; docs/SERVICE.md has every field)
runs_root: runs                  # run folders: runs/<site>/<survey>/
nightly_cron: "0 2 * * *"
sites:
  tower-a:
    bim: [models/tower-a.ifc]
    survey_root: uploads/tower-a   # each sub-folder is one survey; write .complete when uploaded
    preset: default
    config: configs/tower-a.yaml   # optional config overrides"""


class UsageError(BimAlignError):
    """The command line itself is wrong (exit status 2)."""


def _add_common(p: argparse.ArgumentParser, default_preset: str = "default") -> None:
    p.add_argument("--preset", choices=PRESET_NAMES, default=default_preset, help="named config preset")
    p.add_argument("--config", type=Path, default=None, help="YAML/JSON file of config overrides")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override one config field (repeatable; VALUE is YAML, e.g. --set fine.iterations=3000 "
        "--set bim.units=mm); applied after --config and validated the same way",
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="torch device")


def _add_output(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--json",
        action="store_true",
        help="print the flow's full result as JSON instead of the summary table",
    )


def _add_stage_range(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--rerun-from",
        choices=STAGE_NAMES,
        default=None,
        metavar="STAGE",
        help="compute STAGE and every later stage again instead of serving them from the cache "
        "(earlier stages are still served from it); one of: " + ", ".join(STAGE_NAMES),
    )
    p.add_argument(
        "--end-with",
        choices=STAGE_NAMES,
        default=None,
        metavar="STAGE",
        help="stop after STAGE; run.json's not_run names the stages left out and why",
    )


def _stage_range(args: argparse.Namespace) -> dict[str, Any]:
    """The flow's ``rerun_from`` / ``stop_after`` from --rerun-from / --end-with (only those given)."""
    if (
        args.rerun_from
        and args.end_with
        and STAGE_NAMES.index(args.end_with) < STAGE_NAMES.index(args.rerun_from)
    ):
        raise UsageError(
            f"--end-with {args.end_with} comes before --rerun-from {args.rerun_from}: nothing would "
            "run again; give a later --end-with"
        )
    return {k: v for k, v in (("rerun_from", args.rerun_from), ("stop_after", args.end_with)) if v}


_FLOAT = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+")


def parse_sets(items: list[str]) -> dict[str, Any]:
    """``["fine.iterations=3000", "bim.exclude_ids=[a, b]"]`` -> nested overrides; values parsed as YAML.

    Raises ``UsageError`` (one line naming the item) when an item is not ``dotted.path=value``; the
    values themselves are checked by the config validation, like a --config file's."""
    import yaml

    out: dict[str, Any] = {}
    for item in items:
        key, eq, raw = item.partition("=")
        parts = key.strip().split(".")
        if not eq or not all(p.strip() for p in parts):
            raise UsageError(f"--set {item!r}: expected SECTION.FIELD=VALUE, e.g. --set fine.iterations=3000")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as e:
            raise UsageError(
                f"--set {item!r}: the value does not parse as YAML ({' '.join(str(e).split())})"
            ) from e
        if isinstance(value, str) and _FLOAT.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e-3 as a string; on a command line it is a number
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p.strip(), {})
            if not isinstance(nxt, dict):
                raise UsageError(f"--set {item!r}: {p.strip()} was already set to a value, not a section")
            node = nxt
        node[parts[-1].strip()] = value
    return out


def _overrides(args: argparse.Namespace) -> dict[str, Any] | None:
    """The --config file's overrides with --set on top (None when neither was given)."""
    from bim_align.config import _deep_merge, load_overrides

    sets = parse_sets(args.sets)
    if args.config is None:
        return sets or None
    return _deep_merge(load_overrides(args.config), sets)


def _flow_command(
    command: str, run_dir: Path, call: Callable[[], Any], as_json: bool, review_exit: bool = True
) -> int:
    """Run a flow with its log lines in ``run_dir/log.txt``; end with the summary table (or --json).

    A failed run still prints the table (what ran, what failed), then one error line. The exit status
    comes from ``run.json`` (``run_folder.exit_code``); ``review_exit=False`` (the demo) reports a
    finished run needing review as 0."""
    from bim_align.console import display_for, showing
    from bim_align.logs import LOG_NAME, run_logging
    from bim_align.run_summary import summary_lines

    try:
        # the per-stage display on stdout (stderr with --json, whose stdout is the JSON)
        with run_logging(run_dir), showing(display_for(sys.stderr if as_json else sys.stdout)):
            result = call()
    except Exception as e:  # KeyboardInterrupt is not an Exception: main() turns it into exit 130
        lines = summary_lines(run_dir)
        if lines and not as_json:
            print("\n".join(lines))
        if isinstance(e, BimAlignError):
            raise  # main() says it in its own lines
        first = (str(e).strip().splitlines() or [""])[0]
        print(
            f"bim-align {command}: error: the run failed: {type(e).__name__}: {first} (see "
            f"{run_dir / 'run.json'} and {run_dir / LOG_NAME})",
            file=sys.stderr,
        )
        code = _exit_code(run_dir, finished=False)
        return code if code != EXIT_OK else EXIT_FAILED
    if as_json:
        print(json.dumps(result, indent=2, default=str))
    else:
        print("\n".join(summary_lines(run_dir)))
    code = _exit_code(run_dir, finished=True)
    return EXIT_OK if code == EXIT_NEEDS_REVIEW and not review_exit else code


def cmd_synth(args: argparse.Namespace) -> int:
    from bim_align.config import resolve_config
    from bim_align.synthetic.generate import generate_survey

    cfg = resolve_config(args.preset, args.config, parse_sets(args.sets) or None)
    if args.zoo:
        from bim_align.synthetic.zoo import generate_zoo_survey

        info = generate_zoo_survey(
            args.out, seed=args.seed, cfg=cfg.synth, preset=args.preset, displace=args.displace
        )
    else:
        info = generate_survey(args.out, seed=args.seed, cfg=cfg.synth, preset=args.preset)
    print(json.dumps(info, indent=2, default=str))
    return 0


def _exit_code(out: Path, finished: bool) -> int:
    """The exit status for the run recorded in ``out`` (``run_folder.exit_code``'s table).

    A flow that returned normally but recorded no status at all (an older flow) finished: 0."""
    from bim_align.run_folder import exit_code

    if finished and _read_status(out) is None:
        return EXIT_OK
    return exit_code(out)


def _read_status(out: Path) -> str | None:
    try:
        log = json.loads((out / "run.json").read_text())
    except (OSError, ValueError):
        return None
    return log.get("status") if isinstance(log, dict) else None


def _check_out(out: Path, inputs: list[Path | None]) -> None:
    """Refuse an --out that is not new, empty or a bim-align run folder, before anything is written."""
    from bim_align.run_folder import RunFolder

    try:
        RunFolder.check_for_run(out, inputs)
    except InputError as e:
        raise UsageError(str(e)) from e


def cmd_run(args: argparse.Namespace) -> int:
    from bim_align.config import resolve_config
    from bim_align.preflight import preflight

    if (args.images is None) == (args.mcap is None):
        raise UsageError("give exactly one of --images DIR or --mcap FILE")
    sets = parse_sets(args.sets)
    stage_range = _stage_range(args)
    cfg = resolve_config(args.preset, args.config, sets or None)
    _check_out(args.out, [args.images, args.mcap, *args.bim, args.correspondences, args.config])
    report = preflight(
        args.bim, cfg, images=args.images, mcap=args.mcap, correspondences=args.correspondences
    )
    for w in report.warnings:
        print(f"bim-align run: warning: {w}", file=sys.stderr)

    from flows.survey import survey_flow  # imports Prefect: only once the inputs are known to be usable

    return _flow_command(
        "run",
        args.out,
        lambda: survey_flow(
            images=str(args.images) if args.images else None,
            mcap=str(args.mcap) if args.mcap else None,
            bim=[str(b) for b in args.bim],
            out=str(args.out),
            preset=args.preset,
            config_file=str(args.config) if args.config else None,
            correspondences=str(args.correspondences) if args.correspondences else None,
            device=args.device,
            **({"overrides": sets} if sets else {}),
            **stage_range,
        ),
        args.json,
    )


def cmd_demo(args: argparse.Namespace) -> int:
    from bim_align.config import resolve_config

    overrides = _overrides(args)
    stage_range = _stage_range(args)
    resolve_config(
        args.preset, args.config, parse_sets(args.sets) or None
    )  # config errors before Prefect starts

    from flows.survey import demo_flow

    return _flow_command(
        "demo",
        args.out / "run",
        lambda: demo_flow(
            out=str(args.out),
            preset=args.preset,
            seed=args.seed,
            device=args.device,
            overrides=overrides,
            **stage_range,
        ),
        args.json,
        review_exit=False,
    )


def cmd_evaluate(args: argparse.Namespace) -> int:
    from bim_align.evaluate.metrics import evaluate_run

    run = Path(args.run)
    if not run.is_dir():
        raise UsageError(f"run folder {run} does not exist; give the --out folder of a bim-align run")
    if not (run / "run.json").is_file():
        raise UsageError(
            f"{run} is not a bim-align run folder (it has no run.json); give the --out folder of a "
            "bim-align run"
        )
    art = evaluate_run(run, args.correspondences)
    for stage, m in art.stages.items():
        px = m.rmse_px
        cm = m.rmse_cm
        print(
            f"{stage:>8}: 2D RMSE mean {px.get('mean', float('nan')):8.2f} px  median {px.get('median', float('nan')):8.2f}"
            f"  p95 {px.get('p95', float('nan')):8.2f} | 3D mean {cm.get('mean', float('nan')):8.2f} cm"
        )
    print(f"wrote {Path(args.run) / 'metrics.json'}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    if not args.sites.is_file():  # the one usage error with more than a line: the example is the fix
        print(
            f"bim-align serve: error: no site registry at {args.sites}; write one like this (or pass --sites "
            "FILE):",
            file=sys.stderr,
        )
        print(SITES_EXAMPLE, file=sys.stderr)
        return EXIT_USAGE
    from flows.serve import serve

    serve(sites_file=args.sites, watch=not args.no_watch)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="bim-align", description="Automatic BIM-to-as-built alignment from UAV photos."
    )
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="generate a synthetic survey and align it end to end")
    p.add_argument("--out", type=Path, default=Path("demo-out"))
    p.add_argument("--seed", type=int, default=0)
    _add_common(p, default_preset="quick")
    _add_output(p)
    _add_stage_range(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser(
        "run",
        help="align a BIM to a photo survey",
        epilog=RUN_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--images", type=Path, default=None, help="folder of survey photos")
    p.add_argument("--mcap", type=Path, default=None, help="MCAP log with compressed images (and GPS)")
    p.add_argument(
        "--bim", type=Path, nargs="+", required=True, help="BIM file(s): IFC, IFCZIP, OBJ, PLY, STL, GLB"
    )
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument(
        "--correspondences", type=Path, default=None, help="annotated correspondences (evaluation)"
    )
    _add_common(p)
    _add_output(p)
    _add_stage_range(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("evaluate", help="compute metrics.json for a finished run")
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--correspondences", type=Path, required=True)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("synth", help="write a synthetic construction-site survey with ground truth")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--zoo",
        action="store_true",
        help="a site-zoo survey (clutter, basements, unbuilt floors, mesh BIMs without units or up "
        "axis); seeds 1000-1011 are the frozen validation split",
    )
    p.add_argument(
        "--displace",
        type=int,
        default=0,
        metavar="N",
        help="with --zoo: move N built elements 1-5 cm off the BIM on site (truth in site.json bim_displaced)",
    )
    _add_common(p, default_preset="quick")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("serve", help="serve the nightly and upload-triggered deployments")
    p.add_argument("--sites", type=Path, default=Path("sites.yaml"), help="site registry file")
    p.add_argument("--no-watch", action="store_true", help="do not start the upload-folder watcher")
    p.set_defaults(func=cmd_serve)
    return ap


def _say(command: str, lines: list[str]) -> None:
    for line in lines:
        print(f"bim-align {command}: error: {line}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)  # argparse itself exits 2 on a bad command line
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        _say(args.command, e.lines)
        return EXIT_USAGE
    except UsageError as e:
        _say(args.command, str(e).splitlines())
        return EXIT_USAGE
    except BimAlignError as e:
        _say(args.command, str(e).splitlines())
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"bim-align {args.command}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
