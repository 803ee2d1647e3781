"""Initial alignment, ICP with scale and the manual baseline per synthetic seed: 2D/3D RMSE table.

    python3 benchmarks/initial.py [--seeds 0 1 2] [--preset quick] [--work /tmp/bim_initial]
                                  [--variant plain|noup|basement] [--pipeline] [--reuse] [--out initial.md]

Per seed: generate the synthetic survey (kept with ``--reuse``), then build a run folder and run
the library stages directly: load_bim -> run_initial (footprint only, then verified) -> run_icp ->
evaluate_run. The "SfM" part:

- default (fast, isolates these stages): the ground-truth cameras mapped into a random similarity
  frame stand in for the SfM model, the as-built cloud is the survey's ground-truth depth
  back-projected on building pixels (what a perfect MVS would give: visible surfaces only, with
  0.3 % depth noise) and the ground-truth depth maps stand in for the dense stage's, so the numbers
  measure the alignment, not the reconstruction;
- ``--pipeline``: the real SfM, dense and building-extraction stages (slow on 2 cores; with
  ``--reuse`` a run folder that has them already is reused).

Variants (issue 13's hard cases, made from the generator's sites): ``noup`` writes the BIM where no
site.json declares its up axis (it is inferred from the geometry); ``basement`` adds a 4 m deep box
below the ground, 6 m wider than the building on every side, to the BIM only. ``--zoo`` runs the
site zoo instead (tuning seeds below 1000; the validation seeds 1000-1011 only with
``--allow-validation``, to report them), each BIM with its units given and no up axis declared.

Rows per seed: init, icp, manual (Umeyama on the survey's 30 pairs with 2 cm picking noise),
oracle (ground truth in the SfM frame; the floor). Columns: 2D RMSE mean/median/p95 (px) and
3D RMSE mean/median/p95 (cm), over images. A second table: the initial rotation and scale errors
of the footprint-only choice (the paper's 24 hypotheses and the up-constrained yaw search) and of
the verified one, their wall and CPU seconds, and the verified choice's confidence.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

ROWS = ("init", "icp", "manual", "oracle")


def write_colmap(cams: list, sfm_dir: Path) -> None:
    import pycolmap

    sfm_dir.mkdir(parents=True, exist_ok=True)
    rec = pycolmap.Reconstruction()
    for i, c in enumerate(cams, start=1):
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera(
                model="PINHOLE",
                width=c.width,
                height=c.height,
                camera_id=i,
                params=[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]],
            )
        )
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(c.cam_from_world[:3, :3]), c.cam_from_world[:3, 3])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=c.name, camera_id=i, image_id=i), pose)
    rec.write(str(sfm_dir))


def depth_cloud(sv, max_points: int, rng: np.random.Generator) -> np.ndarray:
    """World points of the building pixels of every view's ground-truth depth (z-depth, metres)."""
    bid = sv.label_id("building")
    pts = []
    for name, cam in sv.cameras.items():
        D = sv.depth(name)
        L = sv.labels(name)
        v, u = np.nonzero((L == bid) & np.isfinite(D) & (D > 0))
        if len(u) == 0:
            continue
        z = D[v, u] * (1 + rng.normal(scale=0.003, size=len(u)))
        o, d = cam.rays(np.c_[u + 0.5, v + 0.5])
        d_cam = d @ cam.R.T  # z of the unit ray in the camera frame converts z-depth to range
        pts.append(o + d * (z / d_cam[:, 2])[:, None])
    P = np.vstack(pts)
    return P[rng.choice(len(P), min(max_points, len(P)), replace=False)]


def write_variant_bim(sv, variant: str, out: Path) -> tuple[Path, dict]:
    """The survey's BIM as the variant needs it, and the BimConfig overrides to load it with."""
    import shutil

    if variant == "plain":
        return sv.bim_path, {}
    import trimesh

    out.mkdir(parents=True, exist_ok=True)
    mesh = trimesh.load(str(sv.bim_path), force="mesh", process=False)
    if variant == "basement":
        from bim_align.align import sim3
        from bim_align.synthetic.building import box_mesh

        # The box in the design frame (metres, z-up, ground at 0), written in the BIM's frame.
        D_from_B = sim3.invert_sim3(_bim_from_design(sv))
        V = sim3.apply(D_from_B, np.asarray(mesh.vertices))
        lo, hi = V.min(0), V.max(0)
        bv, bf = box_mesh(np.r_[lo[:2] - 6.0, -4.0], np.r_[hi[:2] + 6.0, -0.05])
        mesh = trimesh.Trimesh(
            np.vstack([mesh.vertices, sim3.apply(sim3.invert_sim3(D_from_B), bv)]),
            np.vstack([mesh.faces, bf + len(mesh.vertices)]),
            process=False,
        )
        path = out / "bim_basement.obj"
        (out / "site.json").write_text(
            json.dumps({k: sv.site[k] for k in ("units", "up_axis", "alpha_cm_per_bim_unit")})
        )
    else:  # noup: no site.json beside it, the units given as a user would
        path = out / "bim.obj"
        shutil.copy(sv.bim_elements_path, out / "bim_elements.json")
    path.write_text(trimesh.exchange.obj.export_obj(mesh, include_normals=False))
    return path, ({"units": sv.units} if variant == "noup" else {})


def _bim_from_design(sv) -> np.ndarray:
    """BIM <- design similarity of a generator site (its bim_to_world composed with the world placement)."""
    from bim_align.synthetic.site import make_site

    return make_site(int(sv.seed)).B_from_D


def fake_sfm_run(sv, run, seed: int):
    """Ground-truth cameras and depth cloud in a random similarity frame, as run-folder artifacts."""
    from bim_align.align import sim3
    from bim_align.artifacts import BuildingCloudArtifact, ReconstructionArtifact
    from bim_align.reconstruct.dense import write_ply

    rng = np.random.default_rng(1000 + seed)
    S = sim3.sim3_matrix(
        np.exp(rng.uniform(-1.5, 1.5)), sim3.project_to_so3(rng.normal(size=(3, 3))), rng.normal(size=3) * 5
    )
    cams = [sim3.transform_camera(c, S) for c in sv.cameras.values()]
    write_colmap(cams, run.sfm_dir)
    recon = ReconstructionArtifact(run_dir=str(run.root), registered=len(cams), total=len(cams))
    for key in ("cameras", "images", "points3D"):
        recon.add_file(key, run.sfm_dir / f"{key}.bin")
    P = sim3.apply(S, depth_cloud(sv, 60000, rng))
    run.dense_dir.mkdir(parents=True, exist_ok=True)
    (run.dense_dir / "depth").mkdir(exist_ok=True)
    s = sim3.decompose_sim3(S)[0]
    for name in sv.cameras:  # ground-truth z-depth in the "SfM" units stands in for the dense stage's maps
        z = np.asarray(sv.depth(name), np.float32)
        np.save(
            run.dense_dir / "depth" / f"{Path(name).stem}.npy", np.where(np.isfinite(z) & (z > 0), z * s, 0.0)
        )
    write_ply(run.building_ply, P, np.full((len(P), 3), 128, np.uint8))
    n = sim3.apply_rotation(S, np.array([[0.0, 0.0, 1.0]]))[0]  # world z-up
    g0 = sim3.apply(S, _ground_point(sv))
    building = BuildingCloudArtifact(
        run_dir=str(run.root), n_points=len(P), ground_plane=[*n.tolist(), float(-n @ g0)]
    )
    building.add_file("building", run.building_ply)
    return recon, building, S


def _ground_point(sv) -> np.ndarray:
    """A point of the ground in the survey's world frame: the median of the ground-labelled pixels of a
    few views back-projected with the true depth (z-up world)."""
    gid = sv.label_id("ground")
    zs = []
    for name in sorted(sv.cameras)[::6]:
        cam, D, L = sv.cameras[name], sv.depth(name), sv.labels(name)
        v, u = np.nonzero((L == gid) & np.isfinite(D) & (D > 0))
        o, d = cam.rays(np.c_[u + 0.5, v + 0.5])
        zs.append((o + d * (D[v, u] / (d @ cam.R.T)[:, 2])[:, None])[:, 2])
    return np.array([0.0, 0.0, float(np.median(np.concatenate(zs)))])


def pipeline_run(sv, run, cfg, reuse: bool = False):
    from bim_align.artifacts import BuildingCloudArtifact, ReconstructionArtifact
    from bim_align.io.images import scan_survey
    from bim_align.priors.building_vote import extract_building
    from bim_align.reconstruct.dense import run_dense
    from bim_align.reconstruct.sfm import run_sfm

    saved = run.root / "benchmark_artifacts.json"
    if reuse and saved.is_file():
        d = json.loads(saved.read_text())
        return (
            ReconstructionArtifact.model_validate(d["recon"]),
            BuildingCloudArtifact.model_validate(d["building"]),
            None,
        )
    survey = scan_survey(sv.images_dir, run.root)
    recon = run_sfm(survey, cfg.sfm, run)
    dense = run_dense(survey, recon, cfg.dense, run)
    building = extract_building(dense, recon, cfg.building, run, survey)
    saved.write_text(
        json.dumps({"recon": recon.model_dump(mode="json"), "building": building.model_dump(mode="json")})
    )
    return recon, building, None


def bench_seed(seed: int, args) -> dict:
    from bim_align.align import sim3
    from bim_align.align.icp import run_icp
    from bim_align.align.initial import run_initial
    from bim_align.config import resolve_config
    from bim_align.evaluate.metrics import evaluate_run
    from bim_align.io.bim import load_bim
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.generate import generate_survey

    cfg = resolve_config(args.preset)
    sdir = Path(args.work) / f"survey_{seed}"
    t0 = time.perf_counter()
    if args.real_facade:
        sdir = Path(args.work) / "survey_real_facade"
    if not (args.reuse and (sdir / "site.json").is_file()):
        if args.real_facade:
            from bim_align.synthetic.real_facade import build_real_facade_case

            build_real_facade_case(sdir)
        elif args.zoo:
            from bim_align.synthetic.zoo import generate_zoo_survey

            generate_zoo_survey(sdir, seed=seed, preset=args.preset)
        else:
            generate_survey(sdir, seed=seed, preset=args.preset)
    t_gen = time.perf_counter() - t0
    sv = load_survey(sdir)
    run = RunFolder(Path(args.work) / ("run_real_facade" if args.real_facade else f"run_{seed}"))
    t0 = time.perf_counter()
    real = args.pipeline or args.real_facade  # the real photos have no depth maps to stand in for MVS
    recon, building, _ = pipeline_run(sv, run, cfg, args.reuse) if real else fake_sfm_run(sv, run, seed)
    t_recon = time.perf_counter() - t0
    if (
        "bim_file" in sv.site
    ):  # a zoo or real-facade BIM declares no up axis (a GLB is Y-up by its spec); its units
        # given as a user would
        bim_path, bim_over = sv.bim_path, {"units": sv.units, "up_axis": args.up_axis}
    else:
        bim_path, bim_over = write_variant_bim(
            sv, args.variant, Path(args.work) / f"bim_{args.variant}_{seed}"
        )
    bim = load_bim([str(bim_path)], cfg.bim.model_copy(update=bim_over), run)
    timed = {}
    for verified in (
        False,
        True,
    ):  # the footprint-only choice first: the verified one is what the ICP row starts from
        t, c = time.perf_counter(), time.process_time()
        init = run_initial(
            bim, building, recon, cfg.init.model_copy(update={"verified": verified}), run, seed=0
        )
        timed[verified] = (init, time.perf_counter() - t, time.process_time() - c)
    init, init_s, init_cpu = timed[True]
    icp = run_icp(bim, building, init, cfg.icp, run)
    metrics = evaluate_run(run.root, sv.correspondences_path)
    conf = init.summary.get("stages_confidence", {}).get("init", {})
    variant = (
        "real facade"
        if args.real_facade
        else sv.site.get("zoo", {}).get("kind", "zoo")
        if args.zoo
        else args.variant
    )
    row = {
        "seed": seed,
        "variant": variant,
        "shape": sv.site.get("building", {}).get("shape"),
        "units": sv.units,
        "up": sv.up_axis,
        "init_s": init_s,
        "init_cpu_s": init_cpu,
        "footprint_s": timed[False][1],
        "footprint_cpu_s": timed[False][2],
        "icp_s": icp.wall_s,
        "gen_s": t_gen,
        "recon_s": t_recon,
        "rotation_index": init.summary["rotation_index"],
        "up_source": init.summary["up_source"],
        "bim_up": f"{init.summary.get('bim_up')}"
        + (" (inferred)" if str(init.summary.get("bim_up_method", "")).startswith("geometry") else ""),
        "confidence": conf.get("level"),
        "margin": conf.get("margin"),
        "score": conf.get("score"),
        "stages": {
            k: {"px": v.rmse_px, "cm": v.rmse_cm, "misses": v.n_ray_misses, "unreg": v.n_unregistered}
            for k, v in metrics.stages.items()
        },
    }
    if "oracle" in metrics.stages:
        T_or = np.asarray(metrics.stages["oracle"].bim_to_sfm)
        for key, T in (
            ("footprint", timed[False][0].bim_to_sfm),
            ("init", init.stages["init"]),
            ("icp", icp.stages["icp"]),
        ):
            d = sim3.sim3_difference(np.asarray(T), T_or)
            row[f"{key}_rot_err_deg"] = d["rotation_deg"]
            row[f"{key}_scale_err"] = d["scale_ratio"] - 1.0
    return row


def _num(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def fmt(d: dict, k: str) -> str:
    v = d.get(k)
    return "-" if v is None else f"{v:.2f}"


def table(rows: list[dict]) -> str:
    out = [
        "| seed | shape | method | 2D mean px | 2D median | 2D p95 | 3D mean cm | 3D median | 3D p95 | misses |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for st in ROWS:
            m = r["stages"].get(st)
            if m is None:
                continue
            out.append(
                f"| {r['seed']} | {r['shape']} | {st} | {fmt(m['px'], 'mean')} | {fmt(m['px'], 'median')} | "
                f"{fmt(m['px'], 'p95')} | {fmt(m['cm'], 'mean')} | {fmt(m['cm'], 'median')} | "
                f"{fmt(m['cm'], 'p95')} | {m['misses']} |"
            )
    nan = float("nan")
    out += [
        "",
        (
            "| seed | variant | BIM up | footprint-only rotation / scale error | verified rotation / scale error | "
            "ICP rotation error | confidence (score, margin) | footprint-only s (CPU s) | verified s (CPU s) |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r['seed']} | {r['variant']} | {r.get('bim_up')} | {r.get('footprint_rot_err_deg', nan):.2f} deg / "
            f"{100 * r.get('footprint_scale_err', nan):+.1f} % | {r.get('init_rot_err_deg', nan):.2f} deg / "
            f"{100 * r.get('init_scale_err', nan):+.1f} % | {r.get('icp_rot_err_deg', nan):.2f} deg | "
            f"{r.get('confidence')} ({_num(r.get('score'))}, {_num(r.get('margin'))}) | "
            f"{r['footprint_s']:.1f} ({r['footprint_cpu_s']:.1f}) | {r['init_s']:.1f} ({r['init_cpu_s']:.1f}) |"
        )
    for key, name in (("footprint", "footprint-only"), ("init", "verified")):
        errs = [r.get(f"{key}_rot_err_deg", 1e9) for r in rows]
        scl = [abs(r.get(f"{key}_scale_err", 1e9)) for r in rows]
        out.append(
            f"- {name}: rotation <= 5 deg on {sum(e <= 5 for e in errs)}/{len(rows)}, scale within 3 % on "
            f"{sum(e <= 0.03 for e in scl)}/{len(rows)}; max rotation {max(errs):.2f} deg, max |scale| "
            f"{100 * max(scl):.1f} %"
        )
    added = [r["init_s"] - r["footprint_s"] for r in rows]
    out.append(
        f"- time added by the verification: {np.mean(added):.1f} s mean, {max(added):.1f} s max (wall); "
        f"{np.mean([r['init_cpu_s'] - r['footprint_cpu_s'] for r in rows]):.1f} CPU s mean"
    )
    for st in ROWS:
        vals = [
            r["stages"][st]["px"].get("mean") for r in rows if st in r["stages"] and r["stages"][st]["px"]
        ]
        cms = [r["stages"][st]["cm"].get("mean") for r in rows if st in r["stages"] and r["stages"][st]["cm"]]
        if vals:
            out.append(
                f"- {st}: 2D mean over seeds {np.mean(vals):.2f} px, 3D mean {np.mean(cms) if cms else float('nan'):.2f} cm"
            )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", default="/tmp/bim_initial")
    ap.add_argument("--pipeline", action="store_true", help="run the real SfM/dense/building stages")
    ap.add_argument(
        "--variant",
        choices=("plain", "noup", "basement"),
        default="plain",
        help="the BIM as written (plain), with no declared up axis, or with a basement added",
    )
    ap.add_argument(
        "--zoo", action="store_true", help="zoo sites (bim_align.synthetic.zoo) instead of the base generator"
    )
    ap.add_argument(
        "--real-facade",
        action="store_true",
        help="the real-photo facade case (bim_align.synthetic.real_facade) through SfM and dense; --seeds ignored",
    )
    ap.add_argument("--up-axis", default=None, help="declare the BIM's up axis (zoo and real-facade cases)")
    ap.add_argument(
        "--allow-validation",
        action="store_true",
        help="let --zoo run the frozen validation seeds 1000-1011 (to report them; never to tune on)",
    )
    ap.add_argument("--reuse", action="store_true", help="keep surveys already generated in --work")
    ap.add_argument("--out", default=None, help="also write the markdown here")
    args = ap.parse_args(argv)
    Path(args.work).mkdir(parents=True, exist_ok=True)
    if args.zoo and not args.allow_validation:
        from bim_align.synthetic.zoo import VALIDATION_SEEDS

        frozen = sorted(set(args.seeds) & set(VALIDATION_SEEDS))
        if frozen:
            ap.error(
                f"seeds {frozen} are the frozen validation split: tune on seeds below 1000 "
                "(--allow-validation only to report them)"
            )
    rows = []
    for seed in [0] if args.real_facade else args.seeds:
        t0 = time.perf_counter()
        rows.append(bench_seed(seed, args))
        print(f"seed {seed}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    md = table(rows)
    print(md)
    if args.out:
        Path(args.out).write_text(md + "\n")
        Path(args.out).with_suffix(".json").write_text(json.dumps(rows, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
