"""The paper's Table 1 (and Tables 2, 3) on synthetic surveys, with per-stage times. Markdown out.

    python3 benchmarks/accuracy.py [--seeds 0 1] [--repeats 5] [--preset quick] [--work /tmp/bim_accuracy]
                                   [--budget-min 45] [--no-ablations] [--out accuracy.md] [--reuse]

For each seed: generate the synthetic survey, run the library stages directly (no Prefect):
survey -> SfM -> dense -> building -> BIM -> initial alignment -> ICP with scale -> M0 + depth, then
``--repeats`` paired coarse -> refined masks -> fine trials (coarse seeded 0..R-1; each coarse result
initialises its fine run, as in the paper) and ``evaluate_run`` on every trial. Rows:

- initial, ICP with scale: deterministic given the seed, one value per seed;
- coarse, fine: mean +- std over the repeats (the paper's five paired trials);
- manual baseline: Umeyama on the survey's 30 BIM/as-built pairs (2 cm picking noise, added by the
  generator), the as-built points mapped from the survey's world frame into the SfM frame by the
  Sim(3) fitted from the SfM cameras to the ground-truth cameras (centres and orientations);
- oracle: the ground-truth BIM->world transform mapped the same way (the best any alignment can do
  given the SfM model).
Both come from ``evaluate_run`` (which finds the ground truth beside the correspondences); when it
does not report them, ``baseline_transforms`` computes them here and they are scored by the same
``evaluate_run`` as stages of an evaluation copy of the run folder. Tables 2 and 3 (K views in coarse, M1 vs M3 masks in fine)
run on the first seed, 2D px only, while the time budget allows.

Budget: quick preset on 2 CPU cores, 45 minutes. A trial that would not finish before the deadline
is skipped and the table says so. Measured defaults that fit are in the closing note of issue 9.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ROW_TITLES = {"init": "Ours (initial alignment)", "icp": "ICP with scale",
              "coarse_3dgs": "Ours (coarse 3DGS, before its ICP polish)", "coarse": "Ours (coarse alignment)",
              "fine": "Ours (fine alignment)", "manual": "Manual baseline (30 pairs, 2 cm noise)",
              "oracle": "Oracle (ground truth in the SfM frame)"}
ROWS = ("init", "icp", "coarse_3dgs", "coarse", "fine", "manual", "oracle")
STATS = (("rmse_px", "mean"), ("rmse_px", "median"), ("rmse_px", "p95"),
         ("rmse_cm", "mean"), ("rmse_cm", "median"), ("rmse_cm", "p95"))


class Budget:
    """Wall-clock deadline; ``allows(estimate)`` says whether a step of that length still fits."""

    def __init__(self, minutes: float):
        self.t0 = time.perf_counter()
        self.deadline = self.t0 + 60.0 * minutes

    def left(self) -> float:
        return self.deadline - time.perf_counter()

    def allows(self, estimate_s: float) -> bool:
        return self.left() > estimate_s

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0


class Timer:
    """Per-stage wall times: ``times[stage] -> list of seconds``."""

    def __init__(self) -> None:
        self.times: dict[str, list[float]] = {}

    def __call__(self, name: str, fn: Callable[..., Any], *a: Any, **kw: Any) -> Any:
        t = time.perf_counter()
        try:
            return fn(*a, **kw)
        finally:
            self.times.setdefault(name, []).append(time.perf_counter() - t)

    def last(self, name: str, default: float = 60.0) -> float:
        v = self.times.get(name)
        return v[-1] if v else default


def stage_value(m: dict[str, Any] | None, group: str, stat: str) -> float | None:
    if not isinstance(m, dict):
        return None
    g = m.get(group) or {}
    for k in (stat, "med") if stat == "median" else (stat,):
        v = g.get(k)
        if isinstance(v, (int, float)) and math.isfinite(v):
            return float(v)
    return None


def rebase(art: Any, run_root: Path) -> Any:
    """The same artifact pointing at a copy of its run folder (file paths are relative)."""
    return art.model_copy(update={"run_dir": str(run_root)})


def copy_run(src: Path, dst: Path, keep: tuple[str, ...]) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    dst.mkdir(parents=True)
    for name in keep:
        p = src / name
        if p.is_dir():
            shutil.copytree(p, dst / name)
        elif p.is_file():
            shutil.copy2(p, dst / name)
    return dst


def baseline_transforms(survey: Any, sfm_dir: Path, seed: int) -> dict[str, np.ndarray]:
    """Manual (Umeyama on the noisy pairs) and oracle BIM->SfM matrices of one survey."""
    from bim_align.align.sim3 import fit_sim3_cameras, umeyama
    from bim_align.io.colmap import read_sparse_model

    model = read_sparse_model(sfm_dir)
    sfm_from_world = fit_sim3_cameras(survey.cameras, model.cameras)
    pairs = survey.correspondences().get("pairs", [])
    out = {"oracle": sfm_from_world @ survey.bim_to_world}
    if len(pairs) >= 3:
        bim = np.array([p["bim"] for p in pairs], dtype=np.float64)
        asb_world = np.array([p["asbuilt"] for p in pairs], dtype=np.float64)
        asb_sfm = asb_world @ sfm_from_world[:3, :3].T + sfm_from_world[:3, 3]
        out["manual"] = umeyama(bim, asb_sfm, with_scale=True)
    return out


def evaluate_matrices(base: Path, dst: Path, mats: dict[str, np.ndarray], corr: Path) -> dict[str, Any]:
    """Score arbitrary BIM->SfM matrices with ``evaluate_run`` on a copy of the run folder."""
    from bim_align.evaluate.metrics import evaluate_run

    copy_run(base, dst, ("survey.json", "run.json", "sfm", "bim"))
    align = json.loads((base / "alignment.json").read_text())
    align["stages"] = {k: v.tolist() for k, v in mats.items()}
    align["bim_to_sfm"] = next(iter(mats.values())).tolist()
    (dst / "alignment.json").write_text(json.dumps(align))
    art = evaluate_run(str(dst), str(corr))
    return {k: v.model_dump() for k, v in art.stages.items()}


def run_seed(seed: int, args: argparse.Namespace, budget: Budget, timer: Timer, log: Callable[[str], None]
             ) -> dict[str, Any]:
    """Everything for one survey; returns {'metrics': {row: [per-trial stage metrics]}, 'ablations', 'notes'}."""
    import torch

    from bim_align.config import preset
    from bim_align.io.images import scan_survey, write_survey
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic.generate import generate_survey
    from bim_align.synthetic.survey import load_survey

    cfg = preset(args.preset)
    cfg.seed = seed
    res: dict[str, Any] = {"metrics": {r: [] for r in ROWS}, "notes": [], "ablations": {}, "trials": []}
    work = args.work / f"seed{seed}"
    sdir = work / "survey"
    if not (args.reuse and (sdir / "site.json").is_file()):
        log(f"seed {seed}: generating the survey")
        timer("synthetic survey", generate_survey, sdir, seed, cfg.synth, args.preset)
    survey = load_survey(sdir)
    corr = survey.correspondences_path
    base = work / "base"
    if base.exists() and not args.reuse:
        shutil.rmtree(base)
    run = RunFolder(base)
    run.start(cfg, "cpu", extra={"benchmark": "accuracy", "seed": seed})
    torch.manual_seed(seed)

    from bim_align.align.initial import run_initial
    from bim_align.io.bim import load_bim
    from bim_align.reconstruct.building import extract_building
    from bim_align.reconstruct.dense import run_dense
    from bim_align.reconstruct.sfm import run_sfm

    cache = base / ".bench"
    cache.mkdir(exist_ok=True)

    def staged(name: str, fn: Callable[..., Any], *a: Any, **kw: Any) -> Any:
        """Run a stage (timed, recorded in run.json); with --reuse, a stage finished before is read back."""
        import bim_align.artifacts as arts

        saved = cache / f"{name}.json"
        if args.reuse and saved.is_file():
            rec = json.loads(saved.read_text())
            log(f"seed {seed}: {name} reused from {saved}")
            return getattr(arts, rec["type"]).model_validate(rec["artifact"])
        with run.stage(name):
            art = timer(name, fn, *a, **kw)
        saved.write_text(json.dumps({"type": type(art).__name__, "artifact": art.model_dump(mode="json")}))
        return art

    log(f"seed {seed}: survey, SfM, dense, building, BIM, initial alignment")
    s_art = staged("survey", scan_survey, survey.images_dir, base)
    write_survey(s_art, run.survey_json)
    recon = staged("sfm", run_sfm, s_art, cfg.sfm, run)
    dense = staged("dense", run_dense, s_art, recon, cfg.dense, run, device="cpu")
    building = staged("building", extract_building, dense, recon, cfg.building, run)
    bim = staged("bim", load_bim, [str(survey.bim_path)], cfg.bim, run)
    init = staged("init", run_initial, bim, building, recon, cfg.init, run, seed=seed)
    res["sfm"] = {"registered": recon.registered, "total": recon.total,
                  "reprojection_px": recon.mean_reprojection_error_px}

    # ICP with scale (a peer, from the initial alignment); its metrics come with the baselines.
    icp = None
    try:
        from bim_align.align.icp import run_icp

        icp = staged("icp", run_icp, bim, building, init, cfg.icp.model_copy(update={"enabled": True}), run)
    except Exception as e:  # the peer must not cost the rest of the table
        res["notes"].append(f"ICP row missing: {type(e).__name__}: {e}")
        traceback.print_exc()

    base_mats: dict[str, np.ndarray] = {"init": np.asarray(init.stages.get("init", init.bim_to_sfm))}
    if icp is not None and "icp" in icp.stages:
        base_mats["icp"] = np.asarray(icp.stages["icp"])
    try:
        # evaluate_run adds the manual and oracle rows itself (ground truth beside the correspondences).
        m = timer("evaluate", evaluate_matrices, base, work / "eval_baselines", base_mats, corr)
        if "manual" not in m or "oracle" not in m:
            extra = {k: v for k, v in baseline_transforms(survey, run.sfm_dir, seed).items() if k not in m}
            m.update({k: v for k, v in evaluate_matrices(base, work / "eval_baselines2", extra, corr).items()
                      if k in extra})
        for k in ("init", "icp", "manual", "oracle"):
            if k in m:
                res["metrics"][k].append(m[k])
    except ImportError as e:
        res["notes"].append(f"metrics unavailable ({e}): no Table 1")
        return res

    try:
        from bim_align.align.refine import run_coarse, run_fine
        from bim_align.priors.stage import run_m0_and_depth, run_refined_masks
    except ImportError as e:
        res["notes"].append(f"coarse/fine rows missing: {e}")
        return res
    priors = staged("priors", run_m0_and_depth, s_art, recon, dense, building, cfg.priors, run)
    keep = ("survey.json", "run.json", "sfm", "dense", "bim", "priors", "alignment.json")

    def trial(tag: str, coarse_cfg: Any, fine_cfg: Any | None, coarse_from: Any = None) -> dict[str, Any]:
        """One coarse (-> refined masks -> fine) trial in its own copy of the run folder.

        ``coarse_from``: a finished coarse AlignmentArtifact to start fine from (the mask ablation).
        """
        rdir = copy_run(base, work / tag, keep)
        rrun = RunFolder(rdir)
        rs, rr, rbim, rp = (rebase(a, rdir) for a in (s_art, recon, bim, priors))
        out: dict[str, Any] = {"tag": tag}
        if coarse_from is None:
            align0 = rebase(init, rdir)
            # The paper starts coarse from the initial alignment, not from the ICP peer.
            (rdir / "alignment.json").write_text(align0.model_dump_json())
            coarse = timer("coarse", run_coarse, rs, rr, rbim, align0, rp, coarse_cfg, rrun, device="cpu")
        else:
            coarse = rebase(coarse_from, rdir)
            (rdir / "alignment.json").write_text(coarse.model_dump_json())
        out["coarse_align"] = coarse
        if fine_cfg is not None:
            rp2 = timer("refined masks", run_refined_masks, rs, rr, rbim, coarse, rp, cfg.priors, rrun, stage="coarse")
            timer("fine", run_fine, rs, rr, rbim, coarse, rp2, fine_cfg, rrun, device="cpu")
        from bim_align.evaluate.metrics import evaluate_run

        out["metrics"] = {k: v.model_dump() for k, v in timer("evaluate", evaluate_run, str(rdir), str(corr)).stages.items()}
        return out

    est = lambda: timer.last("coarse", 120) + timer.last("refined masks", 20) + timer.last("fine", 120) + 10
    for r in range(args.repeats):
        if not budget.allows(est()):
            res["notes"].append(f"seed {seed}: repeats {r}..{args.repeats - 1} skipped (time budget)")
            break
        log(f"seed {seed}: trial {r + 1}/{args.repeats} (coarse seed {r})")
        cc = cfg.coarse.model_copy(update={"seed": r})
        fc = cfg.fine.model_copy(update={"seed": r})
        try:
            t = trial(f"trial{r}", cc, fc)
        except Exception as e:  # a diverged trial is a result too (the paper's K = 5 'N/A')
            res["notes"].append(f"seed {seed} trial {r} failed: {type(e).__name__}: {e}")
            traceback.print_exc()
            continue
        res["trials"].append(t["tag"])
        res.setdefault("coarse_aligns", []).append(t["coarse_align"])
        for k in ("coarse_3dgs", "coarse", "fine"):
            if k in t["metrics"]:
                res["metrics"][k].append(t["metrics"][k])
    fine_runs = [(stage_value(m, "rmse_px", "mean"), i) for i, m in enumerate(res["metrics"]["fine"])]
    fine_runs = [f for f in fine_runs if f[0] is not None]
    if args.report and fine_runs:
        # The paper's Figure 2 shows the paired trial with the lowest fine error: report that one.
        from bim_align.evaluate.report import write_report

        best_dir = work / res["trials"][min(fine_runs)[1]]
        timer("report", write_report, best_dir)
        res["notes"].append(f"seed {seed}: report of the best trial: {best_dir / 'report.html'}")
    if args.ablations and seed == args.seeds[0]:
        res["ablations"] = ablations(args, cfg, base, work, trial, res, budget, timer, log)
    return res


def ablations(args: argparse.Namespace, cfg: Any, base: Path, work: Path, trial: Callable[..., dict[str, Any]],
              res: dict[str, Any], budget: Budget, timer: Timer, log: Callable[[str], None]) -> dict[str, Any]:
    """Table 2 (K views per coarse step) and Table 3 (M1 vs M3 in fine, from the best coarse trial)."""
    out: dict[str, Any] = {"K": {}, "masks": {}, "notes": []}
    if (ROOT / "benchmarks" / "ablations.py").is_file():
        # That script runs Tables 2 and 3 from ground-truth cameras and offers no callable API;
        # here they run on this pipeline's own SfM, initial alignment and priors.
        out["notes"].append("Tables 2 and 3 here use the full pipeline; benchmarks/ablations.py runs them "
                            "from ground-truth cameras")
    k_default = cfg.coarse.views_per_step
    ks = sorted({max(1, k_default // 4), max(1, k_default // 2), k_default})
    reps = max(1, min(args.ablation_repeats, args.repeats))
    for K in ks:
        if K == k_default and res["metrics"]["coarse"]:
            out["K"][K] = [m for m in res["metrics"]["coarse"][:reps]]
            continue
        out["K"][K] = []
        for r in range(reps):
            if not budget.allows(timer.last("coarse", 120) + 10):
                out["notes"].append(f"K={K} repeat {r}: skipped (time budget)")
                break
            log(f"ablation: K={K} repeat {r}")
            try:
                t = trial(f"abl_K{K}_r{r}", cfg.coarse.model_copy(update={"views_per_step": K, "seed": r}), None)
                if "coarse" in t["metrics"]:
                    out["K"][K].append(t["metrics"]["coarse"])
            except Exception as e:
                out["notes"].append(f"K={K} repeat {r} failed ({type(e).__name__}: {e}): N/A as in the paper")
    # masks: from the best coarse trial (lowest 2D RMSE mean), fine with M1 and with M3
    coarse_runs = [(stage_value(m, "rmse_px", "mean"), i) for i, m in enumerate(res["metrics"]["coarse"])]
    coarse_runs = [c for c in coarse_runs if c[0] is not None]
    if coarse_runs:
        best = min(coarse_runs)[1]
        best_tag, best_align = res["trials"][best], res["coarse_aligns"][best]
        for mask in ("M1", "M3"):
            out["masks"][mask] = []
            if mask == cfg.fine.mask and best < len(res["metrics"]["fine"]):
                # The paired fine run of the best coarse trial is already this experiment's first repeat.
                out["masks"][mask].append(res["metrics"]["fine"][best])
            for r in range(len(out["masks"][mask]), reps):
                if not budget.allows(timer.last("fine", 120) + 30):
                    out["notes"].append(f"mask {mask} repeat {r}: skipped (time budget)")
                    break
                log(f"ablation: fine with {mask} from {best_tag}, repeat {r}")
                try:
                    t = trial(f"abl_{mask}_r{r}", None, cfg.fine.model_copy(update={"mask": mask, "seed": r}),
                              coarse_from=best_align)
                    if "fine" in t["metrics"]:
                        out["masks"][mask].append(t["metrics"]["fine"])
                except Exception as e:
                    out["notes"].append(f"mask {mask} repeat {r} failed ({type(e).__name__}: {e})")
    return out


# --- tables ------------------------------------------------------------------------------------------


def fmt(vals: list[float], with_std: bool) -> str:
    if not vals:
        return "N/A"
    m = float(np.mean(vals))
    if with_std and len(vals) > 1:
        return f"{m:.2f} ± {float(np.std(vals, ddof=1)):.2f}"
    return f"{m:.2f}"


def table1(rows: dict[str, list[dict[str, Any]]], title: str) -> str:
    head = ("| Method | 2D RMSE mean (px) | 2D med | 2D p95 | 3D RMSE mean (cm) | 3D med | 3D p95 | trials |\n"
            "|---|---|---|---|---|---|---|---|")
    lines = [f"**{title}**", "", head]
    for r in ROWS:
        ms = rows.get(r, [])
        if r == "coarse_3dgs" and not ms:
            continue  # no ICP polish in this preset: the coarse row is the 3DGS result
        cells = []
        for g, s in STATS:
            vals = [v for v in (stage_value(m, g, s) for m in ms) if v is not None]
            cells.append(fmt(vals, r in ("coarse_3dgs", "coarse", "fine") or len(vals) > 1))
        lines.append(f"| {ROW_TITLES[r]} | " + " | ".join(cells) + f" | {len(ms)} |")
    return "\n".join(lines)


def table_px(rows: dict[Any, list[dict[str, Any]]], label: str, title: str) -> str:
    lines = [f"**{title}**", "", f"| {label} | 2D RMSE mean (px) | 2D med | 2D p95 | runs |", "|---|---|---|---|---|"]
    for k, ms in rows.items():
        cells = [fmt([v for v in (stage_value(m, "rmse_px", s) for m in ms) if v is not None], True)
                 for s in ("mean", "median", "p95")]
        lines.append(f"| {k} | " + " | ".join(cells) + f" | {len(ms)} |")
    return "\n".join(lines)


def times_table(timer: Timer) -> str:
    lines = ["**Stage wall times (s)**", "", "| stage | mean | min | max | calls |", "|---|---|---|---|---|"]
    for k, v in timer.times.items():
        lines.append(f"| {k} | {np.mean(v):.1f} | {np.min(v):.1f} | {np.max(v):.1f} | {len(v)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0],
                    help="synthetic sites; one seed with 5 trials and the ablations fits 45 min on 2 cores")
    ap.add_argument("--repeats", type=int, default=5, help="paired coarse->fine trials per seed (paper: 5)")
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bim_accuracy"))
    ap.add_argument("--budget-min", type=float, default=45.0, help="wall-clock budget; later trials are skipped")
    ap.add_argument("--no-ablations", dest="ablations", action="store_false")
    ap.add_argument("--ablation-repeats", type=int, default=2)
    ap.add_argument("--no-report", dest="report", action="store_false",
                    help="skip the report (overlays, Figure 2) of each seed's best trial")
    ap.add_argument("--reuse", action="store_true", help="reuse generated surveys under --work")
    ap.add_argument("--out", type=Path, default=None, help="also write the markdown here")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the field notes: 1 is faster when loaded)")
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    budget = Budget(args.budget_min)
    timer = Timer()
    args.work.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(f"[{budget.elapsed() / 60:5.1f} min] {msg}", file=sys.stderr, flush=True)

    per_seed: dict[int, dict[str, Any]] = {}
    notes: list[str] = []
    for seed in args.seeds:
        if per_seed and not budget.allows(sum(timer.last(k, 60) for k in ("sfm", "dense", "coarse", "fine"))):
            notes.append(f"seed {seed} skipped (time budget)")
            continue
        try:
            per_seed[seed] = run_seed(seed, args, budget, timer, log)
        except Exception as e:
            notes.append(f"seed {seed} failed: {type(e).__name__}: {e}")
            traceback.print_exc()
        if seed in per_seed:
            notes.extend(per_seed[seed]["notes"])

    out = [f"# Accuracy benchmark ({args.preset} preset, seeds {', '.join(map(str, args.seeds))}, "
           f"{args.repeats} paired coarse->fine trials per seed)", "",
           f"Wall time {budget.elapsed() / 60:.1f} min on {os.cpu_count()} CPU cores "
           f"(budget {args.budget_min:.0f} min), torch threads {args.threads}.", ""]
    for seed, r in per_seed.items():
        sfm = r.get("sfm", {})
        out.append(table1(r["metrics"], f"Table 1, seed {seed} (SfM registered {sfm.get('registered')}/"
                                        f"{sfm.get('total')}, {sfm.get('reprojection_px', float('nan')):.2f} px)"))
        out.append("")
    if len(per_seed) > 1:
        pooled = {k: [m for r in per_seed.values() for m in r["metrics"][k]] for k in ROWS}
        out += [table1(pooled, "Table 1, all seeds pooled (mean ± std over every trial)"), ""]
    for seed, r in per_seed.items():
        ab = r.get("ablations") or {}
        if ab.get("K"):
            out += [table_px({f"K = {k}": v for k, v in ab["K"].items()}, "K",
                             f"Table 2, seed {seed}: views per coarse step"), ""]
        if ab.get("masks"):
            out += [table_px({f"M{k[1:]}": v for k, v in ab["masks"].items()}, "Masks",
                             f"Table 3, seed {seed}: fine-stage masks from the best coarse trial"), ""]
        notes.extend(ab.get("notes", []))
    out += [times_table(timer), ""]
    if notes:
        out += ["Notes:", *[f"- {n}" for n in notes], ""]
    text = "\n".join(out)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0 if per_seed else 1


if __name__ == "__main__":
    sys.exit(main())
