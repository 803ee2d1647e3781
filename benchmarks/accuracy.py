"""The paper's Table 1 (and Tables 2, 3) on synthetic surveys, with per-stage times. Markdown out.

    python3 benchmarks/accuracy.py [--seeds 0 1] [--repeats 5] [--preset quick] [--work /tmp/bim_accuracy]
                                   [--budget-min 45] [--no-ablations] [--out accuracy.md] [--reuse]
    python3 benchmarks/accuracy.py --split validation|tuning [--case real-facade] [--zoo-seeds 3 15]

Sites: ``--seeds`` are the base generator's surveys; ``--zoo-seeds`` site-zoo surveys
(``bim_align.synthetic.zoo``); ``--split validation`` the frozen validation split (zoo seeds
1000-1011, one site of every kind: report them, never tune on them); ``--split tuning`` zoo seeds
0-11 (one of every kind) plus base seeds 0-4 (``--seeds``/``--zoo-seeds`` replace those lists);
``--case real-facade`` the real-photo facade case built from ``../shared/data/real/herz-jesus-p8``.
With a split or a case, one trial per site and no ablations unless asked, and a per-site table
comes first: initial (and coarse, fine) rotation error (deg) and scale error (%) against the
ground truth in the SfM frame, fine 2D RMSE (px), manual baseline (px), the similarity fitted to
the 2D correspondences through the SfM cameras (px; the floor on real photos, where the SfM
cameras differ from the surveyed ones), the ratios, and the final confidence level in
``alignment.json`` when the pipeline writes one. Zoo BIMs declare no
units or up axis (as a user's mesh file); ``--declare-bim`` passes the truth in as ``bim.units``
and ``bim.up_axis``.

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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ROW_TITLES = {
    "init": "Ours (initial alignment)",
    "icp": "ICP with scale",
    "coarse_3dgs": "Ours (coarse 3DGS, before its ICP polish)",
    "coarse": "Ours (coarse alignment)",
    "fine": "Ours (fine alignment)",
    "manual": "Manual baseline (30 pairs, 2 cm noise)",
    "oracle": "Oracle (ground truth in the SfM frame)",
    "fitted": "Similarity fitted to the 2D correspondences (SfM cameras)",
}
ROWS = ("init", "icp", "coarse_3dgs", "coarse", "fine", "manual", "oracle", "fitted")
STATS = (
    ("rmse_px", "mean"),
    ("rmse_px", "median"),
    ("rmse_px", "p95"),
    ("rmse_cm", "mean"),
    ("rmse_cm", "median"),
    ("rmse_cm", "p95"),
)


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
    out["fitted"] = fit_sim3_to_pixels(
        out["oracle"], model.cameras, survey.correspondences()["correspondences"]
    )
    return out


def fit_sim3_to_pixels(T0: np.ndarray, cameras: dict[str, Any], corr: list[dict[str, Any]]) -> np.ndarray:
    """The BIM -> SfM similarity that best explains the annotated pixels through the SfM cameras
    (least squares from ``T0``). On real photos the SfM cameras differ from the surveyed ones
    (principal point, focal), so the mapped truth is not the floor there; this is."""
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from bim_align.align.sim3 import decompose_sim3, sim3_matrix

    corr = [c for c in corr if c["image"] in cameras]
    if len(corr) < 4:
        return T0
    X = np.array([c["bim"] for c in corr], np.float64)
    px = np.array([c["pixel"] for c in corr], np.float64)
    Xm = X.mean(axis=0)
    s0, R0, _ = decompose_sim3(T0)
    c0 = T0[:3, :3] @ Xm + T0[:3, 3]
    groups = {}
    for i, c in enumerate(corr):
        groups.setdefault(c["image"], []).append(i)

    def matrix(q: np.ndarray) -> np.ndarray:
        s, R = s0 * np.exp(q[0]), Rotation.from_rotvec(q[1:4]).as_matrix() @ R0
        return sim3_matrix(s, R, c0 + q[4:7] - s * R @ Xm)

    def residual(q: np.ndarray) -> np.ndarray:
        T = matrix(q)
        Y = X @ T[:3, :3].T + T[:3, 3]
        r = np.empty_like(px)
        for name, idx in groups.items():
            r[idx] = cameras[name].project(Y[idx])[0] - px[idx]
        return r.ravel()

    sol = least_squares(residual, np.zeros(7), x_scale="jac", method="lm")
    return matrix(sol.x)


def evaluate_matrices(base: Path, dst: Path, mats: dict[str, np.ndarray], corr: Path) -> dict[str, Any]:
    """Score arbitrary BIM->SfM matrices with ``evaluate_run`` on a copy of the run folder."""
    from bim_align.align.alignment_file import read_alignment
    from bim_align.evaluate.metrics import evaluate_run

    copy_run(base, dst, ("survey.json", "run.json", "sfm", "bim"))
    align = read_alignment(base) or {}  # an evaluation copy: its alignment.json holds only these matrices
    align["stages"] = {k: v.tolist() for k, v in mats.items()}
    align["bim_to_sfm"] = next(iter(mats.values())).tolist()
    (dst / "alignment.json").write_text(json.dumps(align))
    art = evaluate_run(str(dst), str(corr))
    return {k: v.model_dump() for k, v in art.stages.items()}


@dataclass
class BenchSite:
    """One survey of the benchmark: how to make it and where its work folder goes."""

    label: str
    key: str
    """Work folder name under --work."""
    seed: int
    split: str
    make: Callable[[Path, Any, str], Any]
    """(survey folder, synth config, preset) -> writes the survey."""


def _base_site(seed: int) -> BenchSite:
    from bim_align.synthetic.generate import generate_survey

    return BenchSite(
        f"base {seed}", f"seed{seed}", seed, "tuning", lambda d, c, p: generate_survey(d, seed, c, p)
    )


def _zoo_site(seed: int) -> BenchSite:
    from bim_align.synthetic.zoo import generate_zoo_survey, split_of, zoo_site

    return BenchSite(
        f"zoo {seed} ({zoo_site(seed).kind})",
        f"zoo{seed}",
        seed,
        split_of(seed),
        lambda d, c, p: generate_zoo_survey(d, seed, c, p),
    )


def _real_facade_site() -> BenchSite:
    from bim_align.synthetic.real_facade import build_real_facade_case

    return BenchSite(
        "real facade (herz-jesus-p8)", "real-facade", 0, "real", lambda d, c, p: build_real_facade_case(d)
    )


def select_sites(args: argparse.Namespace) -> list[BenchSite]:
    """The sites the arguments ask for (see the module docstring)."""
    from bim_align.synthetic.zoo import KINDS, VALIDATION_SEEDS

    sites: list[BenchSite] = []
    if args.split == "validation":
        sites += [_zoo_site(s) for s in VALIDATION_SEEDS]
    elif args.split == "tuning":
        sites += [_zoo_site(s) for s in (args.zoo_seeds or range(len(KINDS)))]
        sites += [_base_site(s) for s in (args.seeds or range(5))]
    else:
        sites += [_zoo_site(s) for s in args.zoo_seeds or []]
        if args.seeds or not (args.zoo_seeds or args.case):
            sites += [_base_site(s) for s in (args.seeds or [0])]
    if args.split == "tuning" and any(s.split == "validation" for s in sites):
        raise SystemExit("--split tuning must not include validation seeds (1000-1011)")
    if args.case == "real-facade":
        sites.append(_real_facade_site())
    return sites


LEGACY_BENCH_NAMES = {"load-bim": "bim", "initial-alignment": "init", "m0-and-depth": "priors"}
"""What ``.bench/`` called three stages before the stage names were unified: a --reuse of a folder
prepared then (e.g. the validation reconstructions) reads those records."""


def _bench_record(cache: Path, name: str) -> Path:
    """``.bench/<stage>.json``, or the record of a folder prepared under the old name when only that exists."""
    path, old = cache / f"{name}.json", cache / f"{LEGACY_BENCH_NAMES.get(name, name)}.json"
    return old if not path.is_file() and old.is_file() else path


def read_bench_record(saved: Path, work: Path) -> dict[str, Any]:
    """A ``.bench/`` stage record with its paths moved to ``work`` (the site's folder) when it was
    written under another one: records hold absolute paths (``run_dir``, the survey's images), and a
    work folder moved or copied since must still reuse its stages rather than point at the old place."""
    text = saved.read_text()
    rec = json.loads(text)
    old = rec.get("artifact", {}).get("run_dir")
    if not old or Path(old).parent == work:
        return rec
    src, dst = json.dumps(str(Path(old).parent))[1:-1], json.dumps(str(work))[1:-1]
    return json.loads(text.replace(f'"{src}/', f'"{dst}/').replace(f'"{src}"', f'"{dst}"'))


def pose_errors(T: np.ndarray, T_true: np.ndarray) -> dict[str, float]:
    """Rotation error (deg) and scale error (%) of a BIM -> SfM similarity against the truth."""
    from bim_align.align.sim3 import decompose_sim3, rotation_angle_deg

    s, _, _ = decompose_sim3(T)
    s0, _, _ = decompose_sim3(T_true)
    return {"rot_deg": rotation_angle_deg(T, T_true), "scale_pct": 100.0 * (s / s0 - 1.0)}


class SeedRun:
    """One survey's benchmark run: its config, run folder and the stage slots filled so far.

    Stages run through the stage table (``bim_align.pipeline.run_stage``), by their pipeline names."""

    def __init__(self, site: BenchSite, args: argparse.Namespace, timer: Timer, log: Callable[[str], None]):
        from bim_align.config import preset
        from bim_align.run_folder import RunFolder
        from bim_align.synthetic.survey import load_survey

        self.site, self.args, self.timer, self.log = site, args, timer, log
        self.cfg = cfg = preset(args.preset)
        cfg.seed = site.seed
        self.res: dict[str, Any] = {
            "metrics": {r: [] for r in ROWS},
            "notes": [],
            "ablations": {},
            "trials": [],
            "site": site,
            "errors": {},
            "confidence": None,
        }
        self.work = args.work / site.key
        sdir = self.work / "survey"
        if not (args.reuse and (sdir / "site.json").is_file()):
            log(f"{site.label}: making the survey")
            timer("survey generation", site.make, sdir, cfg.synth, args.preset)
        self.survey = load_survey(sdir)
        if args.declare_bim:  # tell the pipeline what a user would know about the BIM file
            cfg.bim.units = self.survey.units
            cfg.bim.up_axis = self.survey.up_axis.lower()
        self.corr = self.survey.correspondences_path
        self.base = self.work / "base"
        if self.base.exists() and not args.reuse:
            shutil.rmtree(self.base)
        self.run = RunFolder(self.base)
        self.run.start(cfg, "cpu", extra={"benchmark": "accuracy", "seed": site.seed})
        self.cache = self.base / ".bench"
        self.cache.mkdir(exist_ok=True)
        self.slots: dict[str, Any] = {}

    def staged(self, name: str, stage_cfg: Any = None, **context: Any) -> Any:
        """Run a stage of the stage table on ``slots`` (timed, recorded in run.json) and fill its slot;
        with --reuse, a stage finished before is read back."""
        import bim_align.artifacts as arts
        from bim_align.pipeline import run_stage, stage

        saved = _bench_record(self.cache, name)
        if self.args.reuse and saved.is_file() and name in self.args.realign:
            saved.unlink()  # --realign: this stage runs again (the code after it changed)
        if self.args.reuse and saved.is_file():
            rec = read_bench_record(saved, self.work)
            self.log(f"{self.site.label}: {name} reused from {saved}")
            art = getattr(arts, rec["type"]).model_validate(rec["artifact"])
        else:
            with self.run.stage(name):
                art = self.timer(
                    name, run_stage, name, self.slots, stage_cfg or self.cfg, self.run, **context
                )
            (self.cache / f"{name}.json").write_text(
                json.dumps({"type": type(art).__name__, "artifact": art.model_dump(mode="json")})
            )
        self.slots[stage(name).provides] = art
        return art

    def reconstruct(self) -> None:
        """survey -> SfM -> dense -> building -> BIM, and the SfM numbers of the table's title."""
        self.log(f"{self.site.label}: survey, SfM, dense, building, BIM")
        self.staged("survey", image_dir=self.survey.images_dir)
        recon = self.staged("sfm")
        self.staged("dense", device="cpu")
        self.staged("building")
        self.staged("load-bim", bim_paths=[str(self.survey.bim_path)])
        self.res["sfm"] = {
            "registered": recon.registered,
            "total": recon.total,
            "reprojection_px": recon.mean_reprojection_error_px,
        }

    def initial_and_icp(self) -> tuple[Any, Any]:
        """The initial alignment (with its pose errors) and ICP with scale, a peer from it."""
        init = self.staged("initial-alignment")
        res, label = self.res, self.site.label
        try:  # the truth in the SfM frame, for pose errors
            res["truth"] = baseline_transforms(self.survey, self.run.sfm_dir, self.site.seed)
            res["errors"]["init"] = pose_errors(
                np.asarray(init.stages.get("init", init.bim_to_sfm)), res["truth"]["oracle"]
            )
        except Exception as e:  # too few registered cameras to relate the frames
            res["notes"].append(f"{label}: no pose errors ({type(e).__name__}: {e})")
        icp = None
        try:
            icp = self.staged(
                "icp", self.cfg.model_copy(update={"icp": self.cfg.icp.model_copy(update={"enabled": True})})
            )
        except Exception as e:  # the peer must not cost the rest of the table
            res["notes"].append(f"ICP row missing: {type(e).__name__}: {e}")
            traceback.print_exc()
        self.slots["alignment"] = init  # the paper starts coarse from the initial alignment, not the ICP peer
        return init, icp

    def baselines(self, init: Any, icp: Any) -> bool:
        """Rows init, icp, manual, oracle, fitted from evaluation copies; False when metrics are unavailable."""
        res = self.res
        base_mats: dict[str, np.ndarray] = {"init": np.asarray(init.stages.get("init", init.bim_to_sfm))}
        if "truth" in res:
            base_mats["fitted"] = res["truth"]["fitted"]
        if icp is not None and "icp" in icp.stages:
            base_mats["icp"] = np.asarray(icp.stages["icp"])
        try:
            # evaluate_run adds the manual and oracle rows itself (ground truth beside the correspondences).
            m = self.timer(
                "evaluate", evaluate_matrices, self.base, self.work / "eval_baselines", base_mats, self.corr
            )
            if "manual" not in m or "oracle" not in m:
                extra = {
                    k: v
                    for k, v in baseline_transforms(self.survey, self.run.sfm_dir, self.site.seed).items()
                    if k not in m
                }
                m.update(
                    {
                        k: v
                        for k, v in evaluate_matrices(
                            self.base, self.work / "eval_baselines2", extra, self.corr
                        ).items()
                        if k in extra
                    }
                )
            for k in ("init", "icp", "manual", "oracle", "fitted"):
                if k in m:
                    res["metrics"][k].append(m[k])
        except ImportError as e:
            res["notes"].append(f"metrics unavailable ({e}): no Table 1")
            return False
        return True

    def trial(
        self, tag: str, coarse_cfg: Any, fine_cfg: Any | None, coarse_from: Any = None
    ) -> dict[str, Any]:
        """One coarse (-> refined masks -> fine) trial in its own copy of the run folder.

        ``coarse_from``: a finished coarse AlignmentArtifact to start fine from (the mask ablation).
        """
        from bim_align.pipeline import run_stage, stage
        from bim_align.run_folder import RunFolder

        keep = ("survey.json", "run.json", "sfm", "dense", "bim", "priors", "alignment.json")
        rdir = copy_run(self.base, self.work / tag, keep)
        rrun = RunFolder(rdir)
        rslots = {
            k: rebase(v, rdir) for k, v in self.slots.items() if k in ("survey", "recon", "bim", "priors")
        }
        tcfg = self.cfg.model_copy(
            update={"coarse": coarse_cfg or self.cfg.coarse, "fine": fine_cfg or self.cfg.fine}
        )
        out: dict[str, Any] = {"tag": tag}

        def step(name: str, **context: Any) -> Any:
            rslots[stage(name).provides] = art = self.timer(
                name, run_stage, name, rslots, tcfg, rrun, **context
            )
            return art

        rslots["alignment"] = rebase(self.slots["alignment"] if coarse_from is None else coarse_from, rdir)
        (rdir / "alignment.json").write_text(rslots["alignment"].model_dump_json())
        out["coarse_align"] = (
            step("coarse-alignment", device="cpu") if coarse_from is None else rslots["alignment"]
        )
        if fine_cfg is not None:
            step("refined-masks")
            step("fine-alignment", device="cpu")
        out["final_align"] = rslots["alignment"]
        out["metrics"] = {
            k: v.model_dump() for k, v in step("metrics", correspondences=self.corr).stages.items()
        }
        return out

    def paired_trials(self, budget: Budget) -> None:
        """``--repeats`` paired coarse -> refined masks -> fine trials (coarse and fine seeded 0..R-1)."""
        res, label, timer = self.res, self.site.label, self.timer
        for r in range(self.args.repeats):
            if not budget.allows(
                timer.last("coarse-alignment", 120)
                + timer.last("refined-masks", 20)
                + timer.last("fine-alignment", 120)
                + 10
            ):
                res["notes"].append(f"{label}: repeats {r}..{self.args.repeats - 1} skipped (time budget)")
                break
            self.log(f"{label}: trial {r + 1}/{self.args.repeats} (coarse seed {r})")
            try:
                t = self.trial(
                    f"trial{r}",
                    self.cfg.coarse.model_copy(update={"seed": r}),
                    self.cfg.fine.model_copy(update={"seed": r}),
                )
            except Exception as e:  # a diverged trial is a result too (the paper's K = 5 'N/A')
                res["notes"].append(f"{label} trial {r} failed: {type(e).__name__}: {e}")
                traceback.print_exc()
                continue
            res["trials"].append(t["tag"])
            res.setdefault("coarse_aligns", []).append(t["coarse_align"])
            res.setdefault("final_aligns", []).append(t["final_align"])
            if r == 0:
                self._first_trial_errors(t["tag"])
            for k in ("coarse_3dgs", "coarse", "fine"):
                if k in t["metrics"]:
                    res["metrics"][k].append(t["metrics"][k])

    def _first_trial_errors(self, tag: str) -> None:
        from bim_align.align.alignment_file import confidence_of, read_alignment, stage_matrices

        doc = read_alignment(self.work / tag)
        self.res["confidence"] = confidence_of(doc)
        if "truth" in self.res:
            for k, T in stage_matrices(doc).items():
                if k in ("coarse", "fine"):
                    self.res["errors"][k] = pose_errors(T, self.res["truth"]["oracle"])

    def report_best(self) -> None:
        """The paper's Figure 2 shows the paired trial with the lowest fine error: the report of that one."""
        from bim_align.pipeline import run_stage
        from bim_align.run_folder import RunFolder

        fine_runs = [
            (stage_value(m, "rmse_px", "mean"), i) for i, m in enumerate(self.res["metrics"]["fine"])
        ]
        fine_runs = [f for f in fine_runs if f[0] is not None]
        if not fine_runs:
            return
        best = min(fine_runs)[1]
        best_dir = self.work / self.res["trials"][best]
        self.timer(
            "report",
            run_stage,
            "report",
            {"alignment": self.res["final_aligns"][best]},
            self.cfg,
            RunFolder(best_dir),
        )
        self.res["notes"].append(f"{self.site.label}: report of the best trial: {best_dir / 'report.html'}")


def run_seed(
    site: BenchSite, args: argparse.Namespace, budget: Budget, timer: Timer, log: Callable[[str], None]
) -> dict[str, Any]:
    """Everything for one survey; returns {'metrics': {row: [per-trial stage metrics]}, 'ablations', 'notes'}."""
    import torch

    s = SeedRun(site, args, timer, log)
    torch.manual_seed(site.seed)
    s.reconstruct()
    if args.prepare:  # the reconstruction only, for a later --reuse run of the alignment stages
        return s.res
    init, icp = s.initial_and_icp()
    if not s.baselines(init, icp) or args.init_only:
        return s.res
    s.staged("m0-and-depth")
    s.paired_trials(budget)
    if args.report:
        s.report_best()
    if args.ablations and site.key == args.first_site:
        s.res["ablations"] = ablations(args, s.cfg, s.base, s.work, s.trial, s.res, budget, timer, log)
    return s.res


def ablations(
    args: argparse.Namespace,
    cfg: Any,
    base: Path,
    work: Path,
    trial: Callable[..., dict[str, Any]],
    res: dict[str, Any],
    budget: Budget,
    timer: Timer,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """Table 2 (K views per coarse step) and Table 3 (M1 vs M3 in fine, from the best coarse trial)."""
    out: dict[str, Any] = {"K": {}, "masks": {}, "notes": []}
    if (ROOT / "benchmarks" / "ablations.py").is_file():
        # That script runs Tables 2 and 3 from ground-truth cameras and offers no callable API;
        # here they run on this pipeline's own SfM, initial alignment and priors.
        out["notes"].append(
            "Tables 2 and 3 here use the full pipeline; benchmarks/ablations.py runs them "
            "from ground-truth cameras"
        )
    k_default = cfg.coarse.views_per_step
    ks = sorted({max(1, k_default // 4), max(1, k_default // 2), k_default})
    reps = max(1, min(args.ablation_repeats, args.repeats))
    for K in ks:
        if K == k_default and res["metrics"]["coarse"]:
            out["K"][K] = [m for m in res["metrics"]["coarse"][:reps]]
            continue
        out["K"][K] = []
        for r in range(reps):
            if not budget.allows(timer.last("coarse-alignment", 120) + 10):
                out["notes"].append(f"K={K} repeat {r}: skipped (time budget)")
                break
            log(f"ablation: K={K} repeat {r}")
            try:
                t = trial(
                    f"abl_K{K}_r{r}", cfg.coarse.model_copy(update={"views_per_step": K, "seed": r}), None
                )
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
                if not budget.allows(timer.last("fine-alignment", 120) + 30):
                    out["notes"].append(f"mask {mask} repeat {r}: skipped (time budget)")
                    break
                log(f"ablation: fine with {mask} from {best_tag}, repeat {r}")
                try:
                    t = trial(
                        f"abl_{mask}_r{r}",
                        None,
                        cfg.fine.model_copy(update={"mask": mask, "seed": r}),
                        coarse_from=best_align,
                    )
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
    head = (
        "| Method | 2D RMSE mean (px) | 2D med | 2D p95 | 3D RMSE mean (cm) | 3D med | 3D p95 | trials |\n"
        "|---|---|---|---|---|---|---|---|"
    )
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
    lines = [
        f"**{title}**",
        "",
        f"| {label} | 2D RMSE mean (px) | 2D med | 2D p95 | runs |",
        "|---|---|---|---|---|",
    ]
    for k, ms in rows.items():
        cells = [
            fmt([v for v in (stage_value(m, "rmse_px", s) for m in ms) if v is not None], True)
            for s in ("mean", "median", "p95")
        ]
        lines.append(f"| {k} | " + " | ".join(cells) + f" | {len(ms)} |")
    return "\n".join(lines)


def times_table(timer: Timer) -> str:
    lines = ["**Stage wall times (s)**", "", "| stage | mean | min | max | calls |", "|---|---|---|---|---|"]
    for k, v in timer.times.items():
        lines.append(f"| {k} | {np.mean(v):.1f} | {np.min(v):.1f} | {np.max(v):.1f} | {len(v)} |")
    return "\n".join(lines)


def _num(v: float | None, fmt: str = "{:.2f}") -> str:
    return "N/A" if v is None or not math.isfinite(v) else fmt.format(v)


def site_table(per_site: dict[str, dict[str, Any]]) -> str:
    """One row per site: pose errors of init/coarse/fine, fine vs manual 2D RMSE, confidence."""
    head = (
        "| site | split | SfM | init rot (deg) | init scale (%) | coarse rot / scale | fine rot / scale | "
        "fine 2D (px) | manual (px) | fine / manual | fitted (px) | fine / fitted | confidence |\n"
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = ["**Per site**", "", head]
    for r in per_site.values():
        e, sfm, site = r.get("errors", {}), r.get("sfm", {}), r["site"]
        fine = [v for v in (stage_value(m, "rmse_px", "mean") for m in r["metrics"]["fine"]) if v is not None]
        man = [
            v for v in (stage_value(m, "rmse_px", "mean") for m in r["metrics"]["manual"]) if v is not None
        ]
        fit = [
            v for v in (stage_value(m, "rmse_px", "mean") for m in r["metrics"]["fitted"]) if v is not None
        ]
        f, m = (float(np.mean(fine)) if fine else None), (float(np.mean(man)) if man else None)
        ft = float(np.mean(fit)) if fit else None
        ratio = f / m if f is not None and m else None
        ratio_fit = f / ft if f is not None and ft else None
        conf = r.get("confidence") or {}
        level = conf.get("level", "not written")
        if conf.get("score") is not None:
            level += f" ({conf['score']:.2f})" if isinstance(conf["score"], (int, float)) else ""

        def pair(k: str, e: dict = e) -> str:
            return f"{_num(e[k]['rot_deg'])} / {_num(e[k]['scale_pct'], '{:+.1f}')}" if k in e else "N/A"

        lines.append(
            f"| {site.label} | {site.split} | {sfm.get('registered')}/{sfm.get('total')} | "
            f"{_num(e.get('init', {}).get('rot_deg'))} | {_num(e.get('init', {}).get('scale_pct'), '{:+.1f}')} | "
            f"{pair('coarse')} | {pair('fine')} | {_num(f)} | {_num(m)} | {_num(ratio)} | {_num(ft)} | "
            f"{_num(ratio_fit)} | {level} |"
        )
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--seeds",
        type=int,
        nargs="+",
        default=None,
        help="base-generator sites (default 0; one seed with 5 trials and the ablations fits 45 min "
        "on 2 cores)",
    )
    ap.add_argument("--zoo-seeds", type=int, nargs="+", default=None, help="site-zoo sites")
    ap.add_argument(
        "--split",
        choices=("tuning", "validation"),
        default=None,
        help="validation: zoo seeds 1000-1011 (never tune on them); tuning: zoo 0-11 and base 0-4",
    )
    ap.add_argument("--case", choices=("real-facade",), default=None, help="add the real-photo facade case")
    ap.add_argument(
        "--declare-bim",
        action="store_true",
        help="give the pipeline the BIM's true units and up axis (bim.units, bim.up_axis)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="paired coarse->fine trials per site (paper: 5; default 5, 1 with a split or case)",
    )
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bim_accuracy"))
    ap.add_argument(
        "--budget-min", type=float, default=45.0, help="wall-clock budget; later trials are skipped"
    )
    ap.add_argument(
        "--ablations",
        dest="ablations",
        action="store_true",
        default=None,
        help="Tables 2 and 3 on the first site (default on, off with a split or case)",
    )
    ap.add_argument("--no-ablations", dest="ablations", action="store_false")
    ap.add_argument("--ablation-repeats", type=int, default=2)
    ap.add_argument(
        "--no-report",
        dest="report",
        action="store_false",
        help="skip the report (overlays, Figure 2) of each seed's best trial",
    )
    ap.add_argument("--reuse", action="store_true", help="reuse generated surveys under --work")
    ap.add_argument(
        "--prepare",
        action="store_true",
        help="generate the surveys and run survey, SfM, dense, building and BIM only (then --reuse)",
    )
    ap.add_argument(
        "--realign",
        action="store_true",
        help="with --reuse: keep the reconstruction, run the building extraction, initial alignment, ICP and priors again",
    )
    ap.add_argument(
        "--init-only",
        action="store_true",
        help="the initial alignment and its ICP peer only (no priors, no 3DGS trials): with --reuse --realign, "
        "an initial-stage change measured on prepared reconstructions in seconds a site",
    )
    ap.add_argument("--out", type=Path, default=None, help="also write the markdown here")
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads (the field notes: 1 is faster when loaded)"
    )
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.realign = ("building", "initial-alignment", "icp", "m0-and-depth") if args.realign else ()
    split_mode = args.split is not None or args.case is not None or args.zoo_seeds is not None
    args.repeats = args.repeats if args.repeats is not None else (1 if split_mode else 5)
    args.ablations = args.ablations if args.ablations is not None else not split_mode
    sites = select_sites(args)
    args.first_site = sites[0].key if sites else None

    import torch

    torch.set_num_threads(args.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    budget = Budget(args.budget_min)
    timer = Timer()
    args.work.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(f"[{budget.elapsed() / 60:5.1f} min] {msg}", file=sys.stderr, flush=True)

    per_site: dict[str, dict[str, Any]] = {}
    notes: list[str] = []
    for site in sites:
        if per_site and not budget.allows(
            sum(timer.last(k, 60) for k in ("sfm", "dense", "coarse-alignment", "fine-alignment"))
        ):
            notes.append(f"{site.label} skipped (time budget)")
            continue
        try:
            per_site[site.key] = run_seed(site, args, budget, timer, log)
        except Exception as e:
            notes.append(f"{site.label} failed: {type(e).__name__}: {e}")
            traceback.print_exc()
        if site.key in per_site:
            notes.extend(per_site[site.key]["notes"])

    text = markdown(args, sites, per_site, notes, budget, timer, split_mode)
    print(text)
    if args.out:
        args.out.write_text(text)
    return 0 if per_site else 1


def markdown(
    args: argparse.Namespace,
    sites: list[BenchSite],
    per_site: dict[str, dict[str, Any]],
    notes: list[str],
    budget: Budget,
    timer: Timer,
    split_mode: bool,
) -> str:
    """The benchmark's markdown: the per-site table (splits), Tables 1-3, stage times and notes."""
    what = f"split {args.split}" if args.split else "sites " + ", ".join(s.label for s in sites)
    out = [
        (
            f"# Accuracy benchmark ({args.preset} preset, {what}, "
            f"{args.repeats} paired coarse->fine trials per site)"
        ),
        "",
        (
            f"Wall time {budget.elapsed() / 60:.1f} min on {os.cpu_count()} CPU cores "
            f"(budget {args.budget_min:.0f} min), torch threads {args.threads}"
            f"{', BIM units/up axis declared' if args.declare_bim else ''}."
        ),
        "",
    ]
    if split_mode and per_site:
        out += [site_table(per_site), ""]
    for r in per_site.values():
        sfm = r.get("sfm", {})
        out.append(
            table1(
                r["metrics"],
                f"Table 1, {r['site'].label} (SfM registered {sfm.get('registered')}/"
                f"{sfm.get('total')}, {sfm.get('reprojection_px', float('nan')):.2f} px)",
            )
        )
        out.append("")
    if len(per_site) > 1:
        pooled = {k: [m for r in per_site.values() for m in r["metrics"][k]] for k in ROWS}
        out += [table1(pooled, "Table 1, all sites pooled (mean ± std over every trial)"), ""]
    for r in per_site.values():
        ab = r.get("ablations") or {}
        if ab.get("K"):
            out += [
                table_px(
                    {f"K = {k}": v for k, v in ab["K"].items()},
                    "K",
                    f"Table 2, {r['site'].label}: views per coarse step",
                ),
                "",
            ]
        if ab.get("masks"):
            out += [
                table_px(
                    {f"M{k[1:]}": v for k, v in ab["masks"].items()},
                    "Masks",
                    f"Table 3, {r['site'].label}: fine-stage masks from the best coarse trial",
                ),
                "",
            ]
        notes.extend(ab.get("notes", []))
    out += [times_table(timer), ""]
    if notes:
        out += ["Notes:", *[f"- {n}" for n in notes], ""]
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
