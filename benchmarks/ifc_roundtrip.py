"""IFC round trip (issue 17): a survey generated from a real IFC, its progress.ifc reopened and checked.

    python3 benchmarks/ifc_roundtrip.py [--bim FILE ...] [--remove-walls 10] [--remove 0] [--seed 0]
                                        [--box X0 Y0 Z0 X1 Y1 Z1] [--images N] [--work DIR] [--preset quick]
                                        [--reuse] [--own] [--json FILE]
                                        [--rescore DIR] [--set FIELD=VALUE ...]

1. ``bim_align.synthetic.from_bim.generate_bim_survey`` renders a site built from the IFC (default: the
   Schependomlaan ground-floor walls, ``../shared/data/ifc/schependomlaan/XELLA-Begane grond.ifc``),
   with ``--remove-walls`` whole walls (every ``IfcBuildingElementPart`` of an aggregated wall) and
   ``--remove`` single top-exposed parts left off site (``--box``: only the elements whose centre lies
   in that box, in the IFC's units; the others are excluded from the BIM as ``bim.exclude_ids``).
2. The pipeline's stages (``bim_align.pipeline.run_stage``, through ``benchmarks/accuracy.py``'s
   ``SeedRun``): survey, sfm, dense, building, load-bim; then progress under the true alignment (the
   generator's truth mapped into the SfM frame by ``accuracy.baseline_transforms``, the accuracy
   benchmark's oracle) and, with ``--own``, under the pipeline's own alignment (initial, ICP, coarse,
   refined masks, fine).
3. ``progress/progress.ifc`` reopened with ifcopenshell: ``Pset_BimAlignProgress`` on every element,
   its Status equal to ``elements.json``'s, the removed elements ``not_built``; the confusion matrix of
   every status against the truth (``progress/score.py``). Exit 1 when a check fails.

``--rescore DIR``: DIR is an earlier run's ``--work``; its ``<name>`` folder is copied into ``--work``
(never written in place) and only the progress stage runs again (with ``--reuse``, every earlier stage
is read back), e.g. after a change of the status rule or with ``--set`` (progress config fields:
``--set indistinct_distance_factor=0`` is the rule before the indistinct test). About 20 s a run.

The site is a generated one (tuning data, seed below 1000): nothing here is a validation number.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import resource
import shutil
import sys
import time
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))
DEFAULT_IFC = ROOT.parent / "shared" / "data" / "ifc" / "schependomlaan" / "XELLA-Begane grond.ifc"


@functools.cache
def sibling(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as a module (the benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"bench_{name}", Path(__file__).with_name(f"{name}.py"))
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # a dataclass in a script resolves its annotations through it
    spec.loader.exec_module(module)
    return module


def ifc_statuses(path: Path) -> tuple[dict[str, str | None], dict[str, dict[str, Any]]]:
    """(GlobalId -> Status or None without the set, GlobalId -> the set's values) of every element
    progress.ifc must mark: each ``IfcElement`` with geometry that is no opening or other feature."""
    import ifcopenshell
    import ifcopenshell.util.element

    from bim_align.progress.ifc_progress import PSET_NAME

    f = ifcopenshell.open(str(path))
    status: dict[str, str | None] = {}
    values: dict[str, dict[str, Any]] = {}
    for el in f.by_type("IfcElement"):
        if getattr(el, "Representation", None) is None or el.is_a("IfcFeatureElement"):
            continue
        pset = ifcopenshell.util.element.get_psets(el, psets_only=True).get(PSET_NAME)
        status[el.GlobalId] = None if pset is None else pset.get("Status")
        if pset is not None:
            values[el.GlobalId] = pset
    return status, values


def check_roundtrip(run_dir: Path, site: dict[str, Any]) -> dict[str, Any]:
    """Reopen ``progress/progress.ifc`` of a finished run and check it against elements.json and the truth."""
    from bim_align.progress.records import read_elements_json
    from bim_align.progress.score import score_statuses

    truth, offsets = sibling("progress").site_truth(site)
    records, meta = read_elements_json(run_dir / "progress" / "elements.json")
    by_id = {r.id: r for r in records}
    status, _values = ifc_statuses(run_dir / "progress" / "progress.ifc")
    removed = list(site["bim_not_on_site"])
    return {
        "ifc_elements": len(status),
        "without_pset": sorted(g for g, s in status.items() if s is None),
        "assessed": sum(1 for g in status if g in by_id),
        "not_assessed": sorted(g for g, s in status.items() if s == "not_assessed"),
        "status_differs": sorted(g for g, r in by_id.items() if status.get(g) != r.status),
        "not_in_ifc": sorted(g for g in by_id if g not in status),
        "removed": {
            g: {
                "ifc_status": status.get(g),
                "visible_fraction": round(by_id[g].visible_fraction, 3) if g in by_id else None,
                "supported_fraction": round(by_id[g].supported_fraction, 3) if g in by_id else None,
            }
            for g in removed
        },
        "score": score_statuses(records, truth, offsets),
        "tolerances_cm": meta.get("tolerances"),
    }


def checks_pass(res: dict[str, Any], min_visible: float = 0.0) -> list[str]:
    """What failed in a ``check_roundtrip`` result (empty: the round trip holds). A removed element
    must be ``not_built`` unless the run found it not visible."""
    bad = []
    if res["without_pset"]:
        bad.append(f"{len(res['without_pset'])} elements without the property set")
    if res["status_differs"] or res["not_in_ifc"]:
        bad.append(
            f"{len(res['status_differs'])} statuses differ from elements.json, {len(res['not_in_ifc'])} missing"
        )
    wrong = [g for g, r in res["removed"].items() if r["ifc_status"] not in ("not_built", "not_visible")]
    if wrong:
        bad.append(f"removed elements not marked not_built: {wrong}")
    return bad


def ground_sample_cm(survey: Any) -> float:
    """Median over the photos of the footprint of one pixel at the building's centre, in cm: what a
    survey can resolve (a wall thinner than a few of these is a pixel or two in every photo)."""
    from bim_align.reconstruct.dense import read_ply_points

    pts, _ = read_ply_points(survey.asbuilt_mesh_path)
    c = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    per = [np.linalg.norm(cam.center - c) / cam.K[0, 0] for cam in survey.cameras.values()]
    return 100.0 * float(np.median(per))


def _memory_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class RoundTrip:
    """One generated site through the stages, with progress under one or more alignments."""

    def __init__(self, args: argparse.Namespace, log) -> None:
        acc = sibling("accuracy")
        self.acc, self.args, self.log = acc, args, log
        self.timer = acc.Timer()
        site = acc.BenchSite("ifc roundtrip", args.name, args.seed, "tuning", self.make)
        args.declare_bim, args.realign = False, []
        self.sr = acc.SeedRun(site, args, self.timer, log)
        self.site = self.sr.survey.site
        # The pipeline loads the BIM with the generator's filters, so both see the same elements.
        self.sr.cfg.bim = type(self.sr.cfg.bim).model_validate(self.site["bim_config"])
        pcfg = self.sr.cfg.progress
        self.sr.cfg.progress = type(pcfg).model_validate({**pcfg.model_dump(), **args.progress_overrides})

    def make(self, out: Path, synth_cfg: Any, preset: str) -> dict[str, Any]:
        from bim_align.io.bim import read_bim_files
        from bim_align.io.config import BimConfig
        from bim_align.synthetic.from_bim import generate_bim_survey, ids_outside_box

        bim_cfg = BimConfig()
        if self.args.box:
            mesh = read_bim_files(self.args.bim, bim_cfg)
            bim_cfg = BimConfig(exclude_ids=ids_outside_box(mesh, self.args.box[:3], self.args.box[3:]))
        if self.args.images:
            synth_cfg = synth_cfg.model_copy(update={"n_images": self.args.images})
        return generate_bim_survey(
            out,
            self.args.bim,
            n_removed=self.args.remove,
            n_removed_assemblies=self.args.remove_walls,
            seed=self.args.seed,
            cfg=synth_cfg,
            preset=preset,
            bim_cfg=bim_cfg,
        )

    def reconstruct(self) -> None:
        sr = self.sr
        sr.staged("survey", image_dir=sr.survey.images_dir)
        sr.staged("sfm")
        sr.staged("dense", device="cpu")
        sr.staged("building")
        bims = [str(sr.survey.root / p) for p in self.site.get("bim_files", [self.site["bim_file"]])]
        sr.staged("load-bim", bim_paths=bims)

    def progress_under(self, tag: str, alignment: Any) -> dict[str, Any]:
        """The progress stage under ``alignment``; its outputs are kept in ``<work>/<tag>/``."""
        from bim_align.pipeline import run_stage

        sr = self.sr
        slots = {**sr.slots, "alignment": alignment}
        t0 = time.perf_counter()
        art = self.timer(f"progress ({tag})", run_stage, "progress", slots, sr.cfg, sr.run)
        keep = sr.work / tag
        if keep.exists():
            shutil.rmtree(keep)
        shutil.copytree(sr.run.progress_dir, keep / "progress")
        res = check_roundtrip(keep, self.site)
        res.update(wall_s=round(time.perf_counter() - t0, 1), ifc=art.summary.get("ifc"))
        return res

    def oracle(self) -> Any:
        from bim_align.align import sim3
        from bim_align.artifacts import AlignmentArtifact

        T = self.acc.baseline_transforms(self.sr.survey, self.sr.run.sfm_dir, self.args.seed)["oracle"]
        return AlignmentArtifact(
            run_dir=str(self.sr.base),
            bim_to_sfm=T.tolist(),
            stages={"oracle": T.tolist()},
            scale=sim3.decompose_sim3(T)[0],
        )

    def alignment_report(self, own: Any, oracle: Any) -> dict[str, Any]:
        """The pipeline's alignment against the truth (rotation, scale) and the confidence it reported."""
        from bim_align.align.alignment_file import load_alignment

        doc = load_alignment(self.sr.run)
        errs = self.acc.pose_errors(np.asarray(own.bim_to_sfm), np.asarray(oracle.bim_to_sfm))
        return {**errs, "confidence": (doc.confidence or {}).get("level") if doc else None}

    def own(self) -> Any:
        """The pipeline's own alignment, stage by stage as the survey flow runs them."""
        sr = self.sr
        sr.staged("initial-alignment")
        if sr.cfg.icp.enabled:
            sr.staged("icp")
        sr.staged("m0-and-depth")
        sr.staged("coarse-alignment", device="cpu")
        sr.staged("refined-masks")
        return sr.staged("fine-alignment", device="cpu")


def _r(v: float | None) -> str:
    return "-" if v is None else f"{v:.3f}"


def status_table(res: dict[str, Any], title: str) -> str:
    from bim_align.progress.score import confusion_markdown

    sc = res["score"]
    nb = [r["ifc_status"] for r in res["removed"].values()]
    n_pset = res["ifc_elements"] - len(res["without_pset"])
    ifc_line = (
        f"progress.ifc: {res['ifc_elements']} elements, {n_pset} with Pset_BimAlignProgress, "
        f"{res['assessed']} assessed, {len(res['not_assessed'])} not_assessed; "
        f"{len(res['status_differs'])} statuses differ from elements.json"
    )
    n_nb, n_nv = nb.count("not_built"), nb.count("not_visible")
    removed_line = (
        f"removed: {len(nb)}, marked not_built {n_nb}, not_visible {n_nv}, other {len(nb) - n_nb - n_nv}"
    )
    rates = (
        f"visible elements {sc.n_visible}/{sc.n_elements}, accuracy {_r(sc.accuracy)}, not_built precision "
        f"{_r(sc.not_built_precision)}, recall {_r(sc.not_built_recall)}; progress stage {res['wall_s']} s"
    )
    tol = res.get("tolerances_cm") or {}
    tol_line = (
        f"dense cloud spacing {tol.get('cloud_spacing')} cm, support tolerance {tol.get('support')} cm "
        "(a removed part within that of standing surfaces or the ground reads as supported)"
    )
    lines = [confusion_markdown(sc, title), "", ifc_line, removed_line, rates, tol_line]
    if res.get("alignment"):
        a = res["alignment"]
        lines.append(
            f"the alignment: {a['rot_deg']:.2f} deg and {a['scale_pct']:+.1f} % from the truth, "
            f"confidence {a['confidence']}"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bim", type=Path, nargs="+", default=[DEFAULT_IFC], help="IFC file(s) of the building")
    ap.add_argument(
        "--remove-walls", type=int, default=10, help="IFC assemblies (walls of parts) left off site"
    )
    ap.add_argument("--remove", type=int, default=0, help="single top-exposed elements left off site")
    ap.add_argument("--seed", type=int, default=0, help="generator seed (tuning: below 1000)")
    ap.add_argument("--box", type=float, nargs=6, default=None, help="keep elements centred in this box")
    ap.add_argument("--images", type=int, default=None, help="photos (default: the preset's)")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bim-align-bench-ifc"))
    ap.add_argument("--name", default="schependomlaan", help="work folder name under --work")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--reuse", action="store_true", help="keep the survey and finished stages in --work")
    ap.add_argument("--own", action="store_true", help="also under the pipeline's own alignment")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument(
        "--rescore",
        type=Path,
        default=None,
        help="an earlier run's --work: copy its <name> folder into --work and re-run only the progress stage",
    )
    ap.add_argument("--set", dest="sets", action="append", default=[], help="progress config field=value")
    return ap


def prepare_rescore(args: argparse.Namespace) -> None:
    """``--rescore``: a copy of the earlier run's folder in ``--work``, its seed, and ``--reuse``."""
    src, dst = args.rescore / args.name, args.work / args.name
    site = src / "survey" / "site.json"
    if not site.is_file():
        raise SystemExit(f"--rescore {args.rescore}: no {site} (give the --work of a finished run)")
    if src.resolve() != dst.resolve():
        if dst.exists():
            shutil.rmtree(dst)
        shutil.copytree(src, dst, symlinks=True)
    args.seed, args.reuse = int(json.loads(site.read_text())["seed"]), True


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.progress_overrides = {k: yaml.safe_load(v) for k, v in (x.split("=", 1) for x in args.sets)}
    if args.rescore:
        prepare_rescore(args)
    if args.seed >= 1000:
        raise SystemExit("--seed must be below 1000 (seeds 1000+ are reserved for validation)")

    def log(msg: str) -> None:
        print(f"[ifc roundtrip] {msg}", file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    rt = RoundTrip(args, log)
    rt.reconstruct()
    oracle = rt.oracle()
    results = {"oracle": rt.progress_under("oracle", oracle)}
    if args.own:
        own = rt.own()
        results["own"] = rt.progress_under("own", own)
        results["own"]["alignment"] = rt.alignment_report(own, oracle)
    b = rt.site["building"]
    print(
        f"# IFC round trip: {', '.join(b['source'])}, seed {args.seed}, preset {args.preset} (tuning data)\n"
    )
    print(
        f"{b['n_elements']} elements on the generated site ({b['n_removed']} removed: "
        f"{len(rt.site.get('bim_removed_assemblies') or {})} whole walls and single parts), "
        f"{rt.sr.slots['recon'].registered}/{rt.sr.slots['recon'].total} photos registered, "
        f"{ground_sample_cm(rt.sr.survey):.1f} cm per pixel at the building; "
        f"{time.perf_counter() - t0:.0f} s, peak {_memory_mb():.0f} MB resident\n"
    )
    failed = []
    for tag, res in results.items():
        print(
            status_table(res, f"under the {'true' if tag == 'oracle' else 'pipeline'} alignment ({tag})")
            + "\n"
        )
        failed += [f"{tag}: {m}" for m in checks_pass(res)]
    print("stage times (s): " + ", ".join(f"{k} {sum(v):.0f}" for k, v in rt.timer.times.items()))
    for m in failed:
        print(f"FAILED {m}")
    if args.json:
        args.json.write_text(
            json.dumps({k: {**v, "score": v["score"].model_dump()} for k, v in results.items()}, indent=1)
        )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
