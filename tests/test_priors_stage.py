"""The priors stage functions end to end on a ground-truth scene laid out as a run folder."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh
from test_priors_helpers import BUILDING, TREE, make_scene, onnx_depth

from bim_align.artifacts import (
    AlignmentArtifact,
    BimArtifact,
    BuildingCloudArtifact,
    DenseCloudArtifact,
    ReconstructionArtifact,
)
from bim_align.geometry import transform_points
from bim_align.io.bim import add_bim_files
from bim_align.io.images import scan_survey
from bim_align.priors.config import PriorsConfig
from bim_align.priors.masks import MeshMaskRenderer, iou, photo_consistent_masks, read_mask
from bim_align.priors.stage import run_m0_and_depth, run_refined_masks
from bim_align.run_folder import RunFolder


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("stage_scene"), n_views=4)


def _inputs(root):
    run = RunFolder(root)
    survey = scan_survey(root / "images", root)
    recon = ReconstructionArtifact(run_dir=str(root))
    dense = DenseCloudArtifact(run_dir=str(root), depth_dir="dense/depth")
    building = BuildingCloudArtifact(run_dir=str(root))
    bim = add_bim_files(BimArtifact(run_dir=str(root), units="mm", alpha_cm_per_bim_unit=0.1), root / "bim")
    return run, survey, recon, dense, building, bim


def _mean_iou(root, kind, scene):
    return float(
        np.mean(
            [
                iou(
                    read_mask(root / "priors" / "masks" / kind / f"{n[:-4]}.png"), scene.labels[n] == BUILDING
                )
                for n in scene.cameras
            ]
        )
    )


def test_defaults_need_no_model_files_and_refined_masks_beat_m1(scene):
    run, survey, recon, dense, building, bim = _inputs(scene.root)
    cfg = PriorsConfig()
    pri = run_m0_and_depth(survey, recon, dense, building, cfg, run)
    assert pri.segmenter == "surface" and pri.depth_source == "dense_depth_maps"
    log = json.loads(run.run_json.read_text())
    assert log["priors"] == {
        "segmenter": "surface",
        "m0_gate": "zoo_building.onnx",
        "depth_source": "dense_depth_maps",
    }
    assert 0 <= pri.summary["m0_gate_vetoed"] <= 1
    assert pri.summary["computed"] == {"M0": 4, "depth": 4}
    # dense depth default: inverse of the dense z-depth, holes left at 0, every view calibrates to ~identity
    calib = json.loads((scene.root / "priors" / "calibration.json").read_text())
    for v in calib["views"]:
        assert v["ok"] and abs(v["scale"] - 1) < 0.01 and abs(v["shift"]) < 1e-3, v
    name = next(iter(scene.cameras))
    inv = np.load(scene.root / "priors" / "depth" / f"{name[:-4]}.npy")
    z = np.load(scene.root / "dense" / "depth" / f"{name[:-4]}.npy")
    assert inv.dtype == np.float32 and np.allclose(inv[z > 0], 1 / z[z > 0]) and (inv[z == 0] == 0).all()

    # M1 from a slightly wrong coarse alignment (as after the coarse stage), M2 and M3 from it
    T = scene.bim_to_world.copy()
    T[:3, 3] += [0.25, 0.0, 0.1]
    align = AlignmentArtifact(run_dir=str(scene.root), bim_to_sfm=T.tolist(), stages={"coarse": T.tolist()})
    # The paper's M3 = M2 & M0 first (this scene's M0 is near exact: uniform walls and ground, no holes).
    paper = cfg.model_copy(update={"m3_source": "M0"})
    ref = run_refined_masks(survey, recon, bim, align, pri, paper, run, stage="coarse")
    assert set(ref.mask_dirs) == {"M0", "M1", "M2", "M3"} and ref.summary["masks_computed"] == 4
    assert ref.summary["m3_source"] == "M0"
    m0, m1, m3 = (_mean_iou(scene.root, k, scene) for k in ("M0", "M1", "M3"))
    assert m0 > 0.85 and m1 > 0.8
    print(f"IoU M0 {m0:.3f} M1 {m1:.3f} M3 {m3:.3f}")
    assert m3 >= m1, (m0, m1, m3)
    assert json.loads(run.run_json.read_text())["priors"]["instance_segmenter"].startswith("superpixels")
    # every M3 rule records the same per-view agreement for the confidence (priors/summary.json)
    views = json.loads((scene.root / "priors" / "summary.json").read_text())["views"]
    assert set(views) == set(scene.cameras)
    assert all(set(v) == {"m0_m1_iou", "m0_evidence", "m0_trusted"} for v in views.values())
    # The default for the surface M0: an M1 pixel M0 lacks goes only on evidence against the BIM there (the
    # dense depth off it, a neighbour seeing through it). Not worse than M1; the agreement is in summary.json.
    ref = run_refined_masks(survey, recon, bim, align, pri, cfg, run, stage="coarse")
    assert ref.summary["m3_source"] == "evidence_M0" and ref.summary["masks_computed"] == 4
    m3_t = _mean_iou(scene.root, "M3", scene)
    print(f"IoU M3 (trusted M0) {m3_t:.3f}")
    assert m3_t >= m1
    summ = json.loads((scene.root / "priors" / "summary.json").read_text())
    assert set(summ["views"]) == set(scene.cameras) and summ["m0_untrusted"] == []
    assert all(v["m0_trusted"] and 0.5 < v["m0_m1_iou"] <= 1 for v in summ["views"].values())
    assert summ["median_m0_m1_iou"] == ref.summary["median_m0_m1_iou"] > 0.5
    # photo-consistency in M0's holes (the projected cloud's default); still better than M1.
    ref = run_refined_masks(
        survey,
        recon,
        bim,
        align,
        pri,
        cfg.model_copy(update={"m3_source": "photo_consistency"}),
        run,
        stage="coarse",
    )
    assert ref.summary["m3_source"] == "photo_consistency" and ref.summary["masks_computed"] == 4
    m3_pc = _mean_iou(scene.root, "M3", scene)
    print(f"IoU M3 (photo-consistency in M0's holes) {m3_pc:.3f}")
    assert m3_pc >= m1
    # Photo-consistency itself: the tree in front of the building is in M1 in every view but has
    # another colour than the wall behind it in the other views, so it is dropped; the wall is kept.
    mesh = trimesh.load(scene.root / "bim" / "bim.ply", process=False)
    names = list(scene.cameras)
    cams = [scene.cameras[n] for n in names]
    imgs = [cv2.imread(str(scene.root / "images" / n))[..., ::-1] for n in names]
    pcm = photo_consistent_masks(MeshMaskRenderer(transform_points(T, mesh.vertices), mesh.faces), cams, imgs)
    tree_in_m1 = tree_kept = wall = wall_kept = 0
    for n, m in zip(names, pcm):
        m1n = read_mask(scene.root / "priors" / "masks" / "M1" / f"{n[:-4]}.png")
        tree = (scene.labels[n] == TREE) & m1n
        tree_in_m1 += tree.sum()
        tree_kept += (tree & m).sum()
        w = (scene.labels[n] == BUILDING) & m1n
        wall += w.sum()
        wall_kept += (w & m).sum()
    print(f"photo-consistent: tree pixels kept {tree_kept}/{tree_in_m1}, wall {wall_kept}/{wall}")
    assert tree_in_m1 > 100 and tree_kept < 0.2 * tree_in_m1
    assert wall_kept > 0.85 * wall
    # streamed: photos loaded on demand, each view against its neighbours; all 3 others = the same masks
    renderer = MeshMaskRenderer(transform_points(T, mesh.vertices), mesh.faces)
    loads = []
    streamed = photo_consistent_masks(renderer, cams, lambda i: loads.append(i) or imgs[i], neighbours=3)
    assert all((a == b).all() for a, b in zip(streamed, pcm)) and len(loads) <= 2 * len(cams)
    one = photo_consistent_masks(renderer, cams, lambda i: imgs[i], neighbours=3, views=[1])
    assert len(one) == 1 and (one[0] == pcm[1]).all()
    ref = run_refined_masks(survey, recon, bim, align, pri, paper, run, stage="coarse")  # back to the paper's

    # cached per image: a rerun computes nothing; one changed M0 recomputes only that view's masks
    again = run_m0_and_depth(survey, recon, dense, building, cfg, run)
    assert again.summary["computed"] == {"M0": 0, "depth": 0}
    assert again.dropped_depth_views == pri.dropped_depth_views
    assert run_refined_masks(survey, recon, bim, align, again, paper, run).summary["masks_computed"] == 0
    (scene.root / "priors" / "masks" / "M0" / f"{name[:-4]}.png").unlink()
    third = run_m0_and_depth(survey, recon, dense, building, cfg, run)
    assert third.summary["computed"] == {"M0": 1, "depth": 0}
    assert (
        run_refined_masks(survey, recon, bim, align, third, paper, run).summary["masks_computed"] == 0
    )  # same M0 bytes


def test_stub_segmenter_and_onnx_depth_with_dropped_views(scene, tmp_path):
    root = tmp_path / "run"
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns("priors", "run.json"))
    # a synthetic-survey stub: site.json + labels/ in the survey layout
    (root / "labels").mkdir()
    for n, lab in scene.labels.items():
        cv2.imwrite(str(root / "labels" / n), lab)
    (root / "site.json").write_text(
        json.dumps({"label_names": {"0": "sky", "1": "building", "2": "ground", "3": "tree"}})
    )
    # photos whose red channel encodes the true inverse depth, and a depth "network" reading it
    zmax_inv = max(1 / d[d > 0].min() for d in scene.depth.values())
    names = list(scene.cameras)
    for n in names:
        z = scene.depth[n]
        inv = np.where(z > 0, 1 / np.maximum(z, 1e-6), 0)
        img = cv2.imread(str(root / "images" / n))
        img[..., 2] = np.round(255 * inv / zmax_inv).astype(np.uint8)
        if n == names[-1]:
            img[..., 2] = 255 - img[..., 2]  # this view's "network" says near is far: must be dropped
        cv2.imwrite(str(root / "images" / n), img)
    model = onnx_depth(tmp_path / "d.onnx", [1.0, 0.0, 0.0], 0.0)
    run, survey, recon, dense, building, _ = _inputs(root)
    cfg = PriorsConfig(depth_model=str(model), depth_input_size=[120, 160])
    pri = run_m0_and_depth(
        survey, recon, dense, building, cfg.model_copy(update={"segmenter": "synthetic_labels"}), run
    )
    assert pri.segmenter == "synthetic_labels" and pri.depth_source == "onnx_depth:d.onnx"
    assert _mean_iou(root, "M0", scene) == 1.0
    assert (
        list(pri.dropped_depth_views) == [names[-1]] and "non-positive" in pri.dropped_depth_views[names[-1]]
    )
    assert not (root / "priors" / "depth" / f"{names[-1][:-4]}.npy").exists()
    for n in names[:-1]:
        cal = np.load(root / "priors" / "depth" / f"{n[:-4]}.npy")
        z = scene.depth[n]
        sky_free = (z > 0) & (scene.labels[n] != 0)
        rel = np.abs(cal[sky_free] * z[sky_free] - 1)
        assert np.median(rel) < 0.02, np.median(rel)  # 8-bit photo quantisation of 1/z is the limit


def test_configured_onnx_models_drive_both_stages(scene, tmp_path):
    from test_priors_helpers import onnx_prompt_pair
    from test_priors_onnx import COLORS, _nearest_colour_conv, _norm

    root = tmp_path / "run"
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns("priors", "run.json"))
    enc, dec = onnx_prompt_pair(
        tmp_path / "enc.onnx",
        tmp_path / "dec.onnx",
        np.stack([_norm(c) for c in COLORS.values()]),
        hw=(120, 160),
    )
    (tmp_path / "vocab.json").write_text(json.dumps(list(COLORS)))
    (tmp_path / "classes.json").write_text(json.dumps(list(COLORS)))
    files = {
        "instance_encoder": str(enc),
        "instance_decoder": str(dec),
        "instance_vocabulary": str(tmp_path / "vocab.json"),
    }
    run, survey, recon, dense, building, bim = _inputs(root)
    # prompt model only: M0 from the background prompts, M2 from the prompt instances
    cfg = PriorsConfig(**files)
    pri = run_m0_and_depth(survey, recon, dense, building, cfg, run)
    assert pri.segmenter == "prompt_background:onnx_prompt:enc.onnx+dec.onnx"
    assert _mean_iou(root, "M0", scene) > 0.9
    align = AlignmentArtifact(
        run_dir=str(root),
        bim_to_sfm=scene.bim_to_world.tolist(),
        stages={"coarse": scene.bim_to_world.tolist()},
    )
    ref = run_refined_masks(survey, recon, bim, align, pri, cfg, run)
    assert ref.summary["instance_segmenter"].startswith("onnx_prompt") and ref.summary["instances_kept"] >= 0
    assert _mean_iou(root, "M3", scene) >= _mean_iou(root, "M1", scene)
    # a semantic model configured as well takes over M0; the cache notices the new segmenter
    seg_cfg = cfg.model_copy(
        update={
            "segmentation_model": str(_nearest_colour_conv(tmp_path, (120, 160))),
            "segmentation_classes": str(tmp_path / "classes.json"),
        }
    )
    pri2 = run_m0_and_depth(survey, recon, dense, building, seg_cfg, run)
    assert pri2.segmenter == "onnx_semantic:seg.onnx" and pri2.summary["computed"]["M0"] == len(scene.cameras)
    assert _mean_iou(root, "M0", scene) > 0.9


def test_priors_work_and_store_their_masks_and_depth_at_the_working_size(scene, tmp_path):
    root = tmp_path / "run"
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns("priors", "run.json"))
    run, survey, recon, dense, building, bim = _inputs(root)
    T = scene.bim_to_world.copy()
    align = AlignmentArtifact(run_dir=str(root), bim_to_sfm=T.tolist(), stages={"coarse": T.tolist()})
    cfg = PriorsConfig(max_long_side=80)  # the photos are 160 x 120
    pri = run_m0_and_depth(survey, recon, dense, building, cfg, run)
    assert pri.summary["n_depth_ok"] == 4  # the SfM keypoints are rescaled to the working grid
    for mode in ("trusted_M0", "evidence_M0", "photo_consistency"):
        run_refined_masks(survey, recon, bim, align, pri, cfg.model_copy(update={"m3_source": mode}), run)
        for k in ("M0", "M1", "M2", "M3"):
            for n in scene.cameras:
                assert read_mask(root / "priors" / "masks" / k / f"{n[:-4]}.png").shape == (60, 80), (mode, k)
    cams = json.loads((root / "priors" / "cameras.json").read_text())["views"]
    assert set(cams) == set(scene.cameras)
    for n, c in cams.items():
        full = scene.cameras[n]
        assert (c["width"], c["height"]) == (80, 60)
        assert np.allclose(np.asarray(c["K"])[:2], full.K[:2] * 0.5)
        assert np.load(root / "priors" / "depth" / f"{n[:-4]}.npy").shape == (60, 80)
    # the masks at half size are the full-size ones halved: M1 against M1 rendered at 160 x 120
    mesh = trimesh.load(root / "bim" / "bim.ply", process=False)
    full_m1 = MeshMaskRenderer(transform_points(T, mesh.vertices), mesh.faces)
    for n in scene.cameras:
        ref = cv2.resize(
            full_m1.mask(scene.cameras[n]).astype(np.uint8), (80, 60), interpolation=cv2.INTER_AREA
        )
        assert iou(read_mask(root / "priors" / "masks" / "M1" / f"{n[:-4]}.png"), ref > 0) > 0.97, n


def test_default_m3_keeps_the_m1_pixels_a_lost_m0_lacks_without_evidence(scene, tmp_path):
    """A building cloud that lost a wall (a scaffold in front) gives an M0 without it: the default M3 keeps
    M1 there (the dense depth agrees with the BIM), the trusted-M0 rule cut it out (issue 14, zoo 1003)."""
    root = tmp_path / "run"
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns("priors", "run.json"))
    run, survey, recon, dense, building, bim = _inputs(root)
    T = scene.bim_to_world.copy()
    align = AlignmentArtifact(run_dir=str(root), bim_to_sfm=T.tolist(), stages={"coarse": T.tolist()})
    cfg = PriorsConfig()
    pri = run_m0_and_depth(survey, recon, dense, building, cfg, run)
    name = sorted(scene.cameras)[1]
    p = root / "priors" / "masks" / "M0" / f"{name[:-4]}.png"
    m0 = read_mask(p)
    m0[:, 80:] = False  # the wall's right half is not in the building cloud
    cv2.imwrite(str(p), np.where(m0, 255, 0).astype(np.uint8))
    truth = scene.labels[name] == BUILDING
    out = {}
    for mode in ("trusted_M0", "evidence_M0"):
        ref = run_refined_masks(
            survey, recon, bim, align, pri, cfg.model_copy(update={"m3_source": mode}), run
        )
        assert ref.summary["m3_source"] == mode
        m1, m3 = (read_mask(root / "priors" / "masks" / k / f"{name[:-4]}.png") for k in ("M1", "M3"))
        out[mode] = (
            iou(m1, truth),
            iou(m3, truth),
            (m3 & m1 & truth)[:, 80:].sum() / (m1 & truth)[:, 80:].sum(),
        )
    (m1_iou, old, old_kept), (_, new, new_kept) = out["trusted_M0"], out["evidence_M0"]
    assert old_kept < 0.05 and old < m1_iou - 0.1  # the old rule follows the lost M0
    assert new_kept > 0.95 and new >= m1_iou - 0.01, out
    again = run_refined_masks(survey, recon, bim, align, pri, cfg, run)
    assert again.summary["m3_source"] == "evidence_M0" and again.summary["masks_computed"] == 0
    # a view's M3 reads its neighbours' depth: a changed depth map remakes the views it is a neighbour of
    other = sorted(scene.cameras)[2]
    dp = root / "dense" / "depth" / f"{other[:-4]}.npy"
    np.save(dp, np.load(dp) * 1.5)
    assert run_refined_masks(survey, recon, bim, align, pri, cfg, run).summary["masks_computed"] == 4


def test_batches_of_one_survey_build_their_shared_inputs_once(scene, tmp_path, monkeypatch):
    """Built per batch, the SfM model, the segmenter's mesh and every depth map's hash made the M0 stage
    grow as N squared (N = 100 scale survey: 5-12 s a batch, 13 batches). One process builds them once
    per survey while their files do not change; a changed file (a new building cloud, another pose)
    builds them again, and the batches' masks are those of one whole-survey batch."""
    from bim_align.priors import m0_stage, refined_stage
    from bim_align.priors.stage import merge_m0_depth, refined_masks_batch

    root = tmp_path / "run"
    shutil.copytree(scene.root, root, ignore=shutil.ignore_patterns("priors", "run.json"))
    run, survey, recon, dense, building, bim = _inputs(root)
    built = {"m0": 0, "refined": 0}
    for mod, cls, k in ((m0_stage, "_M0Inputs", "m0"), (refined_stage, "_RefinedInputs", "refined")):
        orig = getattr(mod, cls)

        class Counted(orig):  # type: ignore[misc, valid-type]
            def __init__(self, *a, _k=k, **kw):
                built[_k] += 1
                super().__init__(*a, **kw)

        monkeypatch.setattr(mod, cls, Counted)
    cfg = PriorsConfig()
    names = sorted(scene.cameras)
    batches = [m0_stage.m0_depth_batch(survey, recon, dense, building, cfg, run, [n]) for n in names]
    assert built["m0"] == 1
    pri = merge_m0_depth(batches, run)
    T = scene.bim_to_world.copy()
    align = AlignmentArtifact(run_dir=str(root), bim_to_sfm=T.tolist(), stages={"coarse": T.tolist()})
    for n in names:
        refined_masks_batch(survey, recon, bim, align, pri, cfg, run, [n])
    assert built["refined"] == 1
    per_batch = {n: read_mask(root / "priors/masks/M3" / f"{n[:-4]}.png") for n in names}
    # a changed building cloud builds the M0 inputs again (and its masks are recomputed from it)
    ply = root / "dense" / "building.ply"
    ply.write_bytes(ply.read_bytes() + b"\n")
    m0_stage.m0_depth_batch(survey, recon, dense, building, cfg, run, names[:1])
    assert built["m0"] == 2
    # another pose builds the refined inputs again
    T2 = T.copy()
    T2[:3, 3] += 0.01
    align2 = AlignmentArtifact(run_dir=str(root), bim_to_sfm=T2.tolist(), stages={"coarse": T2.tolist()})
    refined_masks_batch(survey, recon, bim, align2, pri, cfg, run, names[:1])
    assert built["refined"] == 2
    # one whole-survey batch, from scratch, makes the same masks
    root2 = tmp_path / "whole"
    shutil.copytree(scene.root, root2, ignore=shutil.ignore_patterns("priors", "run.json"))
    run2, survey2, recon2, dense2, building2, bim2 = _inputs(root2)
    pri2 = run_m0_and_depth(survey2, recon2, dense2, building2, cfg, run2)
    align_w = AlignmentArtifact(run_dir=str(root2), bim_to_sfm=T.tolist(), stages={"coarse": T.tolist()})
    run_refined_masks(survey2, recon2, bim2, align_w, pri2, cfg, run2)
    for n in names:
        assert np.array_equal(read_mask(root2 / "priors/masks/M3" / f"{n[:-4]}.png"), per_batch[n]), n
