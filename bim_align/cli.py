"""The ``bim-align`` command.

A thin wrapper: every subcommand calls a library function or a flow. This is the one module of
``bim_align`` that reaches ``flows/``, lazily, inside the commands that run a flow, so importing
the library never imports Prefect.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from bim_align.config import PRESET_NAMES
from bim_align.errors import BimAlignError


def _add_common(p: argparse.ArgumentParser, default_preset: str = "default") -> None:
    p.add_argument("--preset", choices=PRESET_NAMES, default=default_preset, help="named config preset")
    p.add_argument("--config", type=Path, default=None, help="YAML/JSON file of config overrides")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto", help="torch device")


def cmd_synth(args: argparse.Namespace) -> int:
    from bim_align.config import resolve_config
    from bim_align.synthetic.generate import generate_survey

    cfg = resolve_config(args.preset, args.config)
    info = generate_survey(args.out, seed=args.seed, cfg=cfg.synth, preset=args.preset)
    print(json.dumps(info, indent=2, default=str))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from flows.survey import survey_flow

    if (args.images is None) == (args.mcap is None):
        print("bim-align run: give exactly one of --images DIR or --mcap FILE", file=sys.stderr)
        return 2
    result = survey_flow(
        images=str(args.images) if args.images else None,
        mcap=str(args.mcap) if args.mcap else None,
        bim=[str(b) for b in args.bim],
        out=str(args.out),
        preset=args.preset,
        config_file=str(args.config) if args.config else None,
        correspondences=str(args.correspondences) if args.correspondences else None,
        device=args.device,
    )
    print(json.dumps(result, indent=2, default=str))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from flows.survey import demo_flow

    result = demo_flow(out=str(args.out), preset=args.preset, seed=args.seed, device=args.device)
    print(json.dumps(result, indent=2, default=str))
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from bim_align.evaluate.metrics import evaluate_run

    art = evaluate_run(args.run, args.correspondences)
    for stage, m in art.stages.items():
        px = m.rmse_px
        cm = m.rmse_cm
        print(f"{stage:>8}: 2D RMSE mean {px.get('mean', float('nan')):8.2f} px  median {px.get('median', float('nan')):8.2f}"
              f"  p95 {px.get('p95', float('nan')):8.2f} | 3D mean {cm.get('mean', float('nan')):8.2f} cm")
    print(f"wrote {Path(args.run) / 'metrics.json'}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from flows.serve import serve

    serve(sites_file=args.sites, watch=not args.no_watch)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bim-align", description="Automatic BIM-to-as-built alignment from UAV photos.")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="generate a synthetic survey and align it end to end")
    p.add_argument("--out", type=Path, default=Path("demo-out"))
    p.add_argument("--seed", type=int, default=0)
    _add_common(p, default_preset="quick")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("run", help="align a BIM to a photo survey")
    p.add_argument("--images", type=Path, default=None, help="folder of survey photos")
    p.add_argument("--mcap", type=Path, default=None, help="MCAP log with compressed images (and GPS)")
    p.add_argument("--bim", type=Path, nargs="+", required=True, help="BIM file(s): IFC, IFCZIP, OBJ, PLY, STL, GLB")
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--correspondences", type=Path, default=None, help="annotated correspondences (evaluation)")
    _add_common(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("evaluate", help="compute metrics.json for a finished run")
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--correspondences", type=Path, required=True)
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser("synth", help="write a synthetic construction-site survey with ground truth")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--seed", type=int, default=0)
    _add_common(p, default_preset="quick")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("serve", help="serve the nightly and upload-triggered deployments")
    p.add_argument("--sites", type=Path, default=Path("sites.yaml"), help="site registry file")
    p.add_argument("--no-watch", action="store_true", help="do not start the upload-folder watcher")
    p.set_defaults(func=cmd_serve)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BimAlignError as e:
        print(f"bim-align {args.command}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
