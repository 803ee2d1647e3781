"""Initial alignment, ICP with scale and the manual baseline per synthetic seed: 2D/3D RMSE table.

    python3 benchmarks/initial.py [--seeds 0 1 2] [--preset quick] [--work /tmp/bim_initial]
                                  [--pipeline] [--reuse] [--out initial.md]

Per seed: generate the synthetic survey (kept with ``--reuse``), then build a run folder and run
the library stages directly: load_bim -> run_initial -> run_icp -> evaluate_run. The "SfM" part:

- default (fast, isolates these stages): the ground-truth cameras mapped into a random similarity
  frame stand in for the SfM model, and the as-built cloud is the survey's ground-truth depth
  back-projected on building pixels (what a perfect MVS would give: visible surfaces only, with
  0.3 % depth noise), so the numbers measure the alignment, not the reconstruction;
- ``--pipeline``: the real SfM, dense and building-extraction stages (slow on 2 cores).

Rows per seed: init, icp, manual (Umeyama on the survey's 30 pairs with 2 cm picking noise),
oracle (ground truth in the SfM frame; the floor). Columns: 2D RMSE mean/median/p95 (px) and
3D RMSE mean/median/p95 (cm), over images, plus the initial rotation error against the truth.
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
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=c.width, height=c.height, camera_id=i,
                                                        params=[c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]]))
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


def fake_sfm_run(sv, run, seed: int):
    """Ground-truth cameras and depth cloud in a random similarity frame, as run-folder artifacts."""
    from bim_align.align import sim3
    from bim_align.artifacts import BuildingCloudArtifact, ReconstructionArtifact
    from bim_align.reconstruct.dense import write_ply

    rng = np.random.default_rng(1000 + seed)
    S = sim3.sim3_matrix(np.exp(rng.uniform(-1.5, 1.5)), sim3.project_to_so3(rng.normal(size=(3, 3))),
                         rng.normal(size=3) * 5)
    cams = [sim3.transform_camera(c, S) for c in sv.cameras.values()]
    write_colmap(cams, run.sfm_dir)
    recon = ReconstructionArtifact(run_dir=str(run.root), registered=len(cams), total=len(cams))
    for key in ("cameras", "images", "points3D"):
        recon.add_file(key, run.sfm_dir / f"{key}.bin")
    P = sim3.apply(S, depth_cloud(sv, 60000, rng))
    run.dense_dir.mkdir(parents=True, exist_ok=True)
    write_ply(run.building_ply, P, np.full((len(P), 3), 128, np.uint8))
    building = BuildingCloudArtifact(run_dir=str(run.root), n_points=len(P))
    building.add_file("building", run.building_ply)
    return recon, building, S


def pipeline_run(sv, run, cfg):
    from bim_align.io.images import scan_survey
    from bim_align.reconstruct.building import extract_building
    from bim_align.reconstruct.dense import run_dense
    from bim_align.reconstruct.sfm import run_sfm

    survey = scan_survey(sv.images_dir, run.root)
    recon = run_sfm(survey, cfg.sfm, run)
    dense = run_dense(survey, recon, cfg.dense, run)
    return recon, extract_building(dense, recon, cfg.building, run), None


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
    if not (args.reuse and (sdir / "site.json").is_file()):
        generate_survey(sdir, seed=seed, preset=args.preset)
    t_gen = time.perf_counter() - t0
    sv = load_survey(sdir)
    run = RunFolder(Path(args.work) / f"run_{seed}")
    t0 = time.perf_counter()
    recon, building, _ = pipeline_run(sv, run, cfg) if args.pipeline else fake_sfm_run(sv, run, seed)
    t_recon = time.perf_counter() - t0
    bim = load_bim([str(sv.bim_path)], cfg.bim, run)
    init = run_initial(bim, building, recon, cfg.init, run, seed=0)
    icp = run_icp(bim, building, init, cfg.icp, run)
    metrics = evaluate_run(run.root, sv.correspondences_path)
    row = {"seed": seed, "shape": sv.site.get("building", {}).get("shape"), "units": sv.units, "up": sv.up_axis,
           "init_s": init.wall_s, "icp_s": icp.wall_s, "gen_s": t_gen, "recon_s": t_recon,
           "rotation_index": init.summary["rotation_index"], "up_source": init.summary["up_source"],
           "stages": {k: {"px": v.rmse_px, "cm": v.rmse_cm, "misses": v.n_ray_misses, "unreg": v.n_unregistered}
                      for k, v in metrics.stages.items()}}
    if "oracle" in metrics.stages:
        T_or = np.asarray(metrics.stages["oracle"].bim_to_sfm)
        row["init_rot_err_deg"] = sim3.rotation_angle_deg(np.asarray(init.stages["init"]), T_or)
        row["icp_rot_err_deg"] = sim3.rotation_angle_deg(np.asarray(icp.stages["icp"]), T_or)
    return row


def fmt(d: dict, k: str) -> str:
    v = d.get(k)
    return "-" if v is None else f"{v:.2f}"


def table(rows: list[dict]) -> str:
    out = ["| seed | shape | method | 2D mean px | 2D median | 2D p95 | 3D mean cm | 3D median | 3D p95 | misses |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for st in ROWS:
            m = r["stages"].get(st)
            if m is None:
                continue
            out.append(f"| {r['seed']} | {r['shape']} | {st} | {fmt(m['px'], 'mean')} | {fmt(m['px'], 'median')} | "
                       f"{fmt(m['px'], 'p95')} | {fmt(m['cm'], 'mean')} | {fmt(m['cm'], 'median')} | "
                       f"{fmt(m['cm'], 'p95')} | {m['misses']} |")
    out += ["", "| seed | init rotation error (deg) | ICP rotation error (deg) | chosen rotation | up source | init s | ICP s |",
            "|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['seed']} | {r.get('init_rot_err_deg', float('nan')):.2f} | "
                   f"{r.get('icp_rot_err_deg', float('nan')):.2f} | {r['rotation_index']} | {r['up_source']} | "
                   f"{r['init_s']:.1f} | {r['icp_s']:.1f} |")
    ok = sum(1 for r in rows if r.get("init_rot_err_deg", 1e9) < 15.0)
    out += ["", f"Initial rotation within 15 deg of the truth: {ok}/{len(rows)}."]
    for st in ROWS:
        vals = [r["stages"][st]["px"].get("mean") for r in rows if st in r["stages"] and r["stages"][st]["px"]]
        cms = [r["stages"][st]["cm"].get("mean") for r in rows if st in r["stages"] and r["stages"][st]["cm"]]
        if vals:
            out.append(f"- {st}: 2D mean over seeds {np.mean(vals):.2f} px, 3D mean {np.mean(cms) if cms else float('nan'):.2f} cm")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(10)))
    ap.add_argument("--preset", default="quick")
    ap.add_argument("--work", default="/tmp/bim_initial")
    ap.add_argument("--pipeline", action="store_true", help="run the real SfM/dense/building stages")
    ap.add_argument("--reuse", action="store_true", help="keep surveys already generated in --work")
    ap.add_argument("--out", default=None, help="also write the markdown here")
    args = ap.parse_args(argv)
    Path(args.work).mkdir(parents=True, exist_ok=True)
    rows = []
    for seed in args.seeds:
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
