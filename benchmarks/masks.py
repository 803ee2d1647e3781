"""Mask quality on the site zoo: IoU of M0, M1, M2, M3 with the true building labels, per site.

    python3 benchmarks/masks.py --split tuning|validation [--seeds 0 1] [--work /tmp/bim_masks]
                                [--m0 surface projected_cloud] [--runs /tmp/G] [--rebuild-building]
                                [--gates builtin:zoo_building none]

For each zoo seed of the split (``bim_align.synthetic.zoo``; the validation split is for reporting
only, never for choosing defaults): generate the survey and run SfM, dense and building extraction
(preset quick), or reuse ``RUNS/run_<seed>`` with ``RUNS/survey_<seed>`` when they exist. The BIM
is placed in the SfM frame by the similarity fitted from the SfM cameras to the true ones; M1-M3
use that alignment perturbed by 0.5 deg and 0.5 % of the building diagonal (as after the coarse
stage). Then the priors stages run once per M0 segmenter (each in its own run folder that links
the shared sfm/ and dense/); the surface M0 runs once per ``--gates`` entry (its learned gate, or
none). Prints one row per site and M0 segmenter: the building cloud's
precision and recall and the mean IoU over registered images of M0..M3; writes WORK/masks_<split>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def mean_iou(run_root: Path, kind: str, survey, names: list[str]) -> float:
    from bim_align.priors.masks import iou, read_mask

    b = survey.label_id("building")
    return float(
        np.mean(
            [
                iou(
                    read_mask(run_root / "priors" / "masks" / kind / f"{Path(n).stem}.png"),
                    survey.labels(n) == b,
                )
                for n in names
            ]
        )
    )


def reconstruct(seed: int, work: Path, runs: Path | None) -> tuple[Path, Path]:
    """(survey dir, run dir with sfm/ and dense/{dense,building}.ply and dense/depth/).

    Reused from ``RUNS/run_<seed>`` + ``RUNS/survey_<seed>`` or from the prepared validation layout
    ``RUNS/zoo<seed>/base`` + ``RUNS/zoo<seed>/survey`` (both only read: the priors run links them)."""
    for run_dir, survey_dir in ((f"run_{seed}", f"survey_{seed}"), (f"zoo{seed}/base", f"zoo{seed}/survey")):
        if runs is not None and (runs / run_dir / "dense" / "building.ply").is_file():
            return runs / survey_dir, runs / run_dir
    from bim_align.config import preset
    from bim_align.io.images import scan_survey
    from bim_align.priors.building_vote import extract_building
    from bim_align.reconstruct.dense import run_dense
    from bim_align.reconstruct.sfm import run_sfm
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic import load_survey
    from bim_align.synthetic.zoo import generate_zoo_survey

    sdir, rdir = work / f"survey_{seed}", work / f"run_{seed}"
    if not (rdir / "dense" / "building.ply").is_file():
        cfg = preset("quick")
        if not (sdir / "cameras.json").is_file():
            generate_zoo_survey(sdir, seed, preset="quick")
        run = RunFolder(rdir)
        scan = scan_survey(load_survey(sdir).images_dir, run.root)
        recon = run_sfm(scan, cfg.sfm, run)
        dense = run_dense(scan, recon, cfg.dense, run)
        extract_building(dense, recon, cfg.building, run, scan)
    return sdir, rdir


def dense_ground(run_root: Path, model) -> list[float] | None:
    """The ground plane the building stage finds in a prepared run's dense cloud (prepared runs do not
    store it; the refined masks' evidence_M0 reads it), found as ``segment_building`` finds it."""
    import open3d as o3d

    from bim_align.config import preset
    from bim_align.geometry import median_spacing
    from bim_align.reconstruct.building import find_ground_plane, gravity_up
    from bim_align.reconstruct.dense import read_ply_points

    cfg = preset("quick").building
    P, _ = read_ply_points(run_root / "dense" / "dense.ply")
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(P))
    if cfg.voxel_size_factor > 0:
        pc = pc.voxel_down_sample(cfg.voxel_size_factor * median_spacing(P))
    P = np.asarray(pc.points)
    cams = list(model.cameras.values())
    up, _ = gravity_up(np.array([c.center for c in cams]), np.array([c.R for c in cams]))
    plane, _ = find_ground_plane(
        P, np.array([c.center for c in cams]), up, cfg.ground_distance_factor * median_spacing(P), cfg
    )
    return None if plane is None else [float(x) for x in plane]


def priors_run(src: Path, dst: Path, survey_dir: Path, seed: int, rebuild: bool = False):
    """A fresh run folder ``dst`` linking ``src``'s sfm/ and dense/, with bim/ and the alignment.

    ``rebuild``: link only dense.ply and depth/, and extract the building cloud again with this
    checkout's code (preset quick) into ``dst/dense/building.ply``."""
    import shutil

    import trimesh

    from bim_align.artifacts import (
        AlignmentArtifact,
        BuildingCloudArtifact,
        DenseCloudArtifact,
        ReconstructionArtifact,
    )
    from bim_align.geometry import fit_sim3_cameras
    from bim_align.io.colmap import read_sparse_model
    from bim_align.io.images import scan_survey
    from bim_align.priors.synthetic_inputs import bim_artifact_for_mesh, perturbed
    from bim_align.reconstruct.dense import read_ply_points
    from bim_align.run_folder import RunFolder
    from bim_align.synthetic import load_survey

    shutil.rmtree(dst, ignore_errors=True)
    dst.mkdir(parents=True)
    os.symlink(src.resolve() / "sfm", dst / "sfm")
    if rebuild:
        (dst / "dense").mkdir()
        for d in ("dense.ply", "depth"):
            os.symlink(src.resolve() / "dense" / d, dst / "dense" / d)
    else:
        os.symlink(src.resolve() / "dense", dst / "dense")
    sv = load_survey(survey_dir)
    run = RunFolder(dst)
    model = read_sparse_model(dst / "sfm")
    T = np.linalg.inv(fit_sim3_cameras(model.cameras, sv.cameras)) @ np.asarray(sv.bim_to_world, np.float64)
    mesh = trimesh.load(str(sv.bim_path), force="mesh", process=False)
    # run/bim/ as the load-bim stage writes it (the refined masks read the float64 mesh.npz)
    bim = bim_artifact_for_mesh(run, np.asarray(mesh.vertices), np.asarray(mesh.faces), sv.units, sv.alpha)
    if rebuild:
        from bim_align.config import preset
        from bim_align.priors.building_vote import extract_building

        rec0 = ReconstructionArtifact(
            run_dir=str(dst), registered=len(model.cameras), total=len(sv.cameras), points=0
        )
        den0 = DenseCloudArtifact(run_dir=str(dst), method="cached", n_points=0, depth_dir="dense/depth")
        den0.add_file("dense", dst / "dense" / "dense.ply")
        scan0 = scan_survey(sv.images_dir, dst)
        ground = extract_building(den0, rec0, preset("quick").building, run, scan0).ground_plane
    B, _ = read_ply_points(dst / "dense" / "building.ply")
    Tc = perturbed(T, float(np.linalg.norm(B.max(0) - B.min(0))), 0.5, 0.005, seed)
    align = AlignmentArtifact(
        run_dir=str(dst), bim_to_sfm=Tc.tolist(), stages={"true": T.tolist(), "coarse": Tc.tolist()}
    )
    survey = scan_survey(sv.images_dir, dst)
    recon = ReconstructionArtifact(
        run_dir=str(dst), registered=len(model.cameras), total=len(sv.cameras), points=0
    )
    dense = DenseCloudArtifact(run_dir=str(dst), method="cached", n_points=0, depth_dir="dense/depth")
    dense.add_file("dense", dst / "dense" / "dense.ply")
    building = BuildingCloudArtifact(
        run_dir=str(dst), n_points=len(B), ground_plane=ground if rebuild else dense_ground(dst, model)
    )
    building.add_file("building", dst / "dense" / "building.ply")
    return sv, run, survey, recon, dense, building, bim, align, sorted(model.cameras)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--split", choices=("tuning", "validation"), default="tuning")
    ap.add_argument("--seeds", type=int, nargs="+", help="zoo seeds (default: the split's; tuning 0-7)")
    ap.add_argument(
        "--m0", nargs="+", default=["surface", "projected_cloud"], help="M0 segmenters to compare"
    )
    ap.add_argument(
        "--gates",
        nargs="+",
        default=["builtin:zoo_building", "none"],
        help="the surface M0's gate models to compare (priors.surface_gate_model; 'none': the surface model alone)",
    )
    ap.add_argument("--work", type=Path, default=Path("/tmp/bim_masks"))
    ap.add_argument(
        "--runs",
        type=Path,
        default=None,
        help="reuse RUNS/run_<seed> and RUNS/survey_<seed> (or RUNS/zoo<seed>/{base,survey})",
    )
    ap.add_argument(
        "--rebuild-building",
        action="store_true",
        help="extract the building cloud again from the reused dense cloud with this checkout's code",
    )
    args = ap.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    from bim_align.priors.config import PriorsConfig
    from bim_align.priors.stage import run_m0_and_depth, run_refined_masks
    from bim_align.reconstruct.synthetic_eval import evaluate_reconstruction
    from bim_align.synthetic.zoo import VALIDATION_SEEDS, split_of

    seeds = args.seeds or (list(VALIDATION_SEEDS) if args.split == "validation" else list(range(8)))
    bad = [s for s in seeds if split_of(s) != args.split]
    if bad:
        ap.error(f"seeds {bad} are not in the {args.split} split")
    rows = []
    for seed in seeds:
        sdir, rdir = reconstruct(seed, args.work, args.runs)
        from bim_align.synthetic import load_survey

        q = None
        variants = [(m0, gate) for m0 in args.m0 for gate in (args.gates if m0 == "surface" else ["none"])]
        for m0, gate in variants:
            t0 = time.perf_counter()
            label = m0 if gate == "none" else f"{m0}+gate"
            sv, run, survey, recon, dense, building, bim, align, names = priors_run(
                rdir, args.work / f"priors_{seed}_{label}", sdir, seed, args.rebuild_building
            )
            q = q or evaluate_reconstruction(run.root, load_survey(sdir))
            cfg = PriorsConfig(segmenter=m0, surface_gate_model=None if gate == "none" else gate)
            pri = run_m0_and_depth(survey, recon, dense, building, cfg, run)
            run_refined_masks(survey, recon, bim, align, pri, cfg, run, stage="coarse")
            row = {
                "seed": seed,
                "kind": str(sv.site.get("zoo", {}).get("kind")),
                "M0 source": label,
                "precision": q.get("building_precision", float("nan")),
                "recall": q.get("building_recall", float("nan")),
                "views": f"{len(names)}/{len(sv.cameras)}",
            }
            for k in ("M0", "M1", "M2", "M3"):
                row[k] = mean_iou(run.root, k, sv, names)
            row["s/site"] = time.perf_counter() - t0
            rows.append(row)
            print(row, flush=True)
    cols = list(rows[0])
    print(
        f"\nMask IoU with the true building labels (mean over registered images), {args.split} split, coarse pose"
    )
    print(" | ".join(f"{c:>15}" for c in cols))
    for r in rows:
        print(" | ".join(f"{r[c]:>15.3f}" if isinstance(r[c], float) else f"{r[c]!s:>15}" for c in cols))
    args.work.mkdir(parents=True, exist_ok=True)
    (args.work / f"masks_{args.split}.json").write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
