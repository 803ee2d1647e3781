"""Reconstruction stages: SfM, our MVS and building extraction, checked against ground truth.

Fast tests: SfM + MVS on 4 real Herz-Jesu photos at low resolution (ground-truth cameras), the
building segmentation on a synthetic cloud with known labels, the geometry helpers, bad input.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from bim_align.artifacts import ReconstructionArtifact
from bim_align.cameras import Camera
from bim_align.errors import InputError, StageError
from bim_align.geometry import camera_up, fit_sim3_cameras, look_at, median_spacing, transform_points
from bim_align.io.colmap import read_sparse_model
from bim_align.io.images import scan_survey
from bim_align.reconstruct.building import segment_building
from bim_align.reconstruct.config import BuildingConfig, DenseConfig, SfmConfig
from bim_align.reconstruct.dense import depth_to_sfm_resolution, read_ply_points, run_dense
from bim_align.reconstruct.mvs import _box, _sample_depth
from bim_align.reconstruct.quality import camera_center_errors
from bim_align.reconstruct.sfm import run_sfm
from bim_align.run_folder import RunFolder

HJ = "real/herz-jesus-p8"
SUBSET = ["0002.jpg", "0003.jpg", "0004.jpg", "0005.jpg"]


def gt_cameras(root: Path) -> dict[str, Camera]:
    gt = json.loads((root / "gt_cameras.json").read_text())["images"]
    out = {}
    for n, d in gt.items():
        T = np.eye(4)
        T[:3, :3] = d["R"]
        T[:3, 3] = d["t"]
        out[n] = Camera(n, np.array(d["K"], float), T, d["width"], d["height"])
    return out


@pytest.fixture(scope="module")
def hj_subset(shared_data: Path, tmp_path_factory: pytest.TempPathFactory):
    """SfM of 4 real photos (SIFT at 640 px) and our MVS at 160 px."""
    src = shared_data / HJ
    if not src.is_dir():
        pytest.skip(f"{src} not present")
    base = tmp_path_factory.mktemp("hj4")
    img = base / "images"
    img.mkdir()
    for n in SUBSET:
        shutil.copy(src / "images" / n, img / n)
    run = RunFolder(base / "run")
    survey = scan_survey(img, run.root)
    recon = run_sfm(survey, SfmConfig(max_image_size=640, max_num_features=4096), run)
    dense = run_dense(
        survey, recon, DenseConfig(max_image_size=160, num_depth_planes=48, refine_passes=1), run
    )
    return {"src": src, "run": run, "survey": survey, "recon": recon, "dense": dense}


def test_sfm_registers_real_subset_near_ground_truth(hj_subset):
    recon = hj_subset["recon"]
    assert recon.registered == 4 and recon.total == 4 and recon.unregistered == []
    assert 0 < recon.mean_reprojection_error_px < 1.0
    assert recon.points > 500 and recon.mean_track_length > 2.0
    run = hj_subset["run"]
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (run.sfm_dir / f).is_file()
    model = read_sparse_model(run.sfm_dir)
    assert sorted(model.cameras) == SUBSET  # image names as given
    _, errs = camera_center_errors(model.cameras, gt_cameras(hj_subset["src"]))
    # the 4 cameras span ~3 m; SIFT at 640 px: a few cm
    assert max(errs.values()) < 0.05, errs


def test_dense_depth_agrees_with_sparse_points(hj_subset):
    """MVS depth at the SfM points' pixels matches their triangulated depth (independent data)."""
    run, dense = hj_subset["run"], hj_subset["dense"]
    assert dense.method == "torch_mvs" and dense.n_points > 2000
    model = read_sparse_model(run.sfm_dir)
    rels, valid = [], []
    for name, cam in model.cameras.items():
        D = np.load(run.root / dense.depth_dir / f"{Path(name).stem}.npy")
        assert D.shape == (cam.height, cam.width) and D.dtype == np.float32  # SfM camera resolution
        valid.append((D > 0).mean())
        uv, z = cam.project(model.points[model.visibility[name]])
        ui, vi = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        inside = (ui >= 0) & (vi >= 0) & (ui < cam.width) & (vi < cam.height)
        d = D[vi[inside], ui[inside]]
        ok = d > 0
        rels.append(np.abs(d[ok] - z[inside][ok]) / z[inside][ok])
    rel = np.concatenate(rels)
    assert np.mean(valid) > 0.25
    assert np.median(rel) < 0.01, np.median(rel)
    P, C = read_ply_points(run.dense_ply)
    assert len(P) == dense.n_points and C.std() > 5  # coloured
    # fused points lie in front of the cameras, within the sparse cloud's extent
    lo, hi = np.percentile(model.points, [1, 99], axis=0)
    margin = 0.2 * (hi - lo)
    inside_box = np.all((P > lo - margin) & (P < hi + margin), axis=1)
    assert inside_box.mean() > 0.9


def test_failed_sfm_keeps_previous_output_and_names_survey(hj_subset, tmp_path: Path):
    """3 good photos + 3 noise images: 50% registered < 90% asked -> StageError; sfm/ untouched."""
    src = hj_subset["src"]
    img = tmp_path / "mixed"
    img.mkdir()
    for n in SUBSET[:3]:
        shutil.copy(src / "images" / n, img / n)
    rng = np.random.default_rng(0)
    for i in range(3):
        cv2.imwrite(str(img / f"noise{i}.jpg"), rng.integers(0, 255, (300, 400, 3), dtype=np.uint8))
    run = RunFolder(tmp_path / "run")
    run.sfm_dir.mkdir(parents=True)
    (run.sfm_dir / "previous_good.txt").write_text("keep me")
    survey = scan_survey(img, run.root)
    with pytest.raises(StageError) as e:
        run_sfm(
            survey, SfmConfig(max_image_size=480, max_num_features=2048, min_registered_fraction=0.9), run
        )
    assert str(img) in str(e.value) and "noise" in str(e.value)
    assert (run.sfm_dir / "previous_good.txt").read_text() == "keep me"


def test_too_few_images_is_input_error(hj_subset, tmp_path: Path):
    survey = hj_subset["survey"].model_copy(update={"images": hj_subset["survey"].images[:2]})
    with pytest.raises(InputError, match=str(Path(survey.image_dir))):
        run_sfm(survey, SfmConfig(), RunFolder(tmp_path / "run"))


def _synthetic_site(rng: np.random.Generator):
    """Ground plane (tilted frame), a box building, a separate car-sized box, cameras above."""
    spacing = 0.1
    g = np.mgrid[-15:15:spacing, -15:15:spacing].reshape(2, -1).T
    ground = np.c_[g, rng.normal(0, 0.01, len(g))]

    def box_surface(lo, hi):
        pts = []
        for axis in range(3):
            for side in (lo[axis], hi[axis]):
                others = [a for a in range(3) if a != axis]
                a = np.arange(lo[others[0]], hi[others[0]], spacing)
                b = np.arange(lo[others[1]], hi[others[1]], spacing)
                A, B = np.meshgrid(a, b)
                P = np.zeros((A.size, 3))
                P[:, others[0]], P[:, others[1]], P[:, axis] = A.ravel(), B.ravel(), side
                pts.append(P)
        P = np.concatenate(pts)
        return P[P[:, 2] > 0.05]  # no bottom face

    building = box_surface(np.array([-4.0, -3.0, 0.0]), np.array([4.0, 3.0, 6.0]))
    car = box_surface(np.array([8.0, 8.0, 0.0]), np.array([10.0, 9.0, 1.5]))
    P = np.concatenate([ground, building, car])
    lab = np.r_[np.zeros(len(ground)), np.ones(len(building)), 2 * np.ones(len(car))]
    # cameras on an oblique orbit looking at the building centre
    centers, rots = [], []
    for a in np.linspace(0, 2 * np.pi, 12, endpoint=False):
        c = np.array([20 * np.cos(a), 20 * np.sin(a), 14.0])
        centers.append(c)
        rots.append(look_at(c, np.zeros(3))[:3, :3])
    # an arbitrary similarity: the SfM frame is not Z-up
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    q *= np.sign(np.linalg.det(q))
    s, t = 0.37, np.array([3.0, -2.0, 5.0])
    to_sfm = lambda X: s * X @ q.T + t
    rots_sfm = np.array([R @ q.T for R in rots])
    return to_sfm(P), lab, to_sfm(np.array(centers)), rots_sfm, q, s


def test_segment_building_precision_recall_and_ground_plane():
    rng = np.random.default_rng(1)
    P, lab, centers, rots, q, _ = _synthetic_site(rng)
    C = np.full((len(P), 3), 128, np.uint8)
    seg = segment_building(P, C, centers, rots, BuildingConfig())
    assert seg.ground_plane is not None
    true_up = q @ np.array([0, 0, 1.0])
    assert np.degrees(np.arccos(np.clip(seg.ground_plane[:3] @ true_up, -1, 1))) < 2.0
    assert np.all(centers @ seg.ground_plane[:3] + seg.ground_plane[3] > 0)  # normal towards cameras
    from scipy.spatial import cKDTree

    _, i = cKDTree(P).query(seg.points, k=1)
    precision = (lab[i] == 1).mean()
    bld = P[lab == 1]
    dk, _ = cKDTree(seg.points).query(bld, k=1)
    recall = (dk < 2 * seg.info["spacing"]).mean()
    assert precision > 0.97 and recall > 0.9, (precision, recall)
    assert len(seg.cluster_sizes) >= 2  # the car is its own cluster
    assert seg.eps == pytest.approx(BuildingConfig().eps_factor * seg.info["spacing"])


def test_camera_up_and_spacing():
    _, _, _, rots, q, _ = _synthetic_site(np.random.default_rng(2))
    up = camera_up(rots)
    assert up @ (q @ np.array([0, 0, 1.0])) > 0.99  # horizontal parts cancel around the orbit
    g = np.mgrid[0:10, 0:10, 0:1].reshape(3, -1).T * 0.25
    assert median_spacing(g.astype(float)) == pytest.approx(0.25)


def test_fit_sim3_cameras_recovers_similarity():
    rng = np.random.default_rng(3)
    cams = {}
    for i in range(6):
        R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        R *= np.sign(np.linalg.det(R))
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
        cams[f"{i}"] = Camera(f"{i}", np.eye(3), T, 10, 10)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    q *= np.sign(np.linalg.det(q))
    S = np.eye(4)
    S[:3, :3], S[:3, 3] = 2.5 * q, [1.0, 2.0, 3.0]
    moved = {}
    for n, c in cams.items():
        # x_cam = R x + t with x = S^-1 x' (scale folded into the translation)
        T = np.eye(4)
        T[:3, :3] = c.R @ q.T
        T[:3, 3] = 2.5 * c.t - T[:3, :3] @ S[:3, 3]
        moved[n] = Camera(n, np.eye(3), T, 10, 10)
    F = fit_sim3_cameras(cams, moved)
    np.testing.assert_allclose(F, S, atol=1e-9)
    X = rng.normal(size=(5, 3))
    np.testing.assert_allclose(transform_points(F, X), X @ (2.5 * q).T + S[:3, 3], atol=1e-9)


def test_depth_resampling_and_bilinear_sampling():
    K_lo = np.array([[50.0, 0, 40], [0, 50.0, 30], [0, 0, 1]])
    cam = Camera("a", np.array([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]]), np.eye(4), 160, 120)
    D = np.full((60, 80), 5.0, np.float32)
    D[:, 40:] = 7.0
    out = depth_to_sfm_resolution(D, K_lo, cam)
    assert out.shape == (120, 160)
    assert np.all(out[:, :80] == 5.0) and np.all(out[:, 80:] == 7.0)  # edge kept, no mixing
    ramp = np.tile(np.arange(10, dtype=np.float32) + 101, (5, 1))
    uv = np.array([[2.5, 2.5], [3.0, 2.5], [5.25, 1.5]])  # pixel centres at +0.5
    np.testing.assert_allclose(_sample_depth(ramp, uv), [103.0, 103.5, 105.75], atol=1e-4)
    step = ramp.copy()
    step[:, 5:] = 200.0  # across a depth edge: nearest, never a mix of the two surfaces
    np.testing.assert_allclose(_sample_depth(step, np.array([[4.9, 1.5], [5.1, 1.5]])), [105.0, 200.0])


def test_box_mean_matches_opencv():
    import torch

    x = np.random.default_rng(4).random((1, 20, 30)).astype(np.float32)
    ours = _box(torch.from_numpy(x), 5).numpy()[0]
    ref = cv2.blur(x[0], (5, 5), borderType=cv2.BORDER_CONSTANT)
    # interior equals OpenCV's box filter; borders average only the pixels inside
    np.testing.assert_allclose(ours[2:-2, 2:-2], ref[2:-2, 2:-2], atol=1e-5)
    np.testing.assert_allclose(ours[0, 0], x[0, :3, :3].mean(), atol=1e-6)


def test_run_dense_rejects_cuda_without_cuda(hj_subset, tmp_path: Path):
    import pycolmap

    if pycolmap.has_cuda:
        pytest.skip("pycolmap has CUDA here")
    with pytest.raises(InputError, match="CUDA"):
        run_dense(
            hj_subset["survey"], hj_subset["recon"], DenseConfig(method="patch_match_cuda"), hj_subset["run"]
        )
    assert isinstance(hj_subset["recon"], ReconstructionArtifact)


def test_colmap_workspace_depths_round_trip(hj_subset, tmp_path: Path):
    """The CUDA path's plumbing on CPU: our depths written as a COLMAP workspace (undistorted
    cameras) and read back by ``colmap_depths_to_sfm`` give the same depths; stereo_fusion runs."""
    import pycolmap

    from bim_align.reconstruct.dense import colmap_depths_to_sfm

    run, dense = hj_subset["run"], hj_subset["dense"]
    model = read_sparse_model(run.sfm_dir)
    ws = tmp_path / "ws"
    ws.mkdir()
    pycolmap.undistort_images(
        str(ws),
        str(run.sfm_dir),
        hj_subset["survey"].image_dir,
        output_type="COLMAP",
        undistort_options=pycolmap.UndistortCameraOptions(max_image_size=200),
    )
    rec = pycolmap.Reconstruction(str(ws / "sparse"))
    for sub in ("depth_maps", "normal_maps"):
        (ws / "stereo" / sub).mkdir(parents=True, exist_ok=True)
    for img in rec.images.values():
        cu = rec.cameras[img.camera_id]
        cs = model.cameras[img.name]
        D = np.load(run.root / dense.depth_dir / f"{Path(img.name).stem}.npy")
        grid = Camera(img.name, np.asarray(cu.calibration_matrix()), cs.cam_from_world, cu.width, cu.height)
        Du = depth_to_sfm_resolution(D, cs.K, grid)
        N = np.zeros(Du.shape + (3,), np.float32)
        N[..., 2] = -1
        v = Du[Du > 0]
        pycolmap.DepthMap.from_array(Du, float(v.min()), float(v.max())).write(
            str(ws / "stereo" / "depth_maps" / f"{img.name}.geometric.bin")
        )
        pycolmap.NormalMap.from_array(N).write(
            str(ws / "stereo" / "normal_maps" / f"{img.name}.geometric.bin")
        )
    out = tmp_path / "back"
    out.mkdir()
    assert colmap_depths_to_sfm(ws, model, out) == 4
    for name in SUBSET:
        a = np.load(out / f"{Path(name).stem}.npy")
        b = np.load(run.root / dense.depth_dir / f"{Path(name).stem}.npy")
        ok = (a > 0) & (b > 0)
        assert ok.mean() > 0.1 and np.median(np.abs(a[ok] - b[ok]) / b[ok]) < 1e-6
    pycolmap.stereo_fusion(
        str(ws / "fused.ply"),
        str(ws),
        workspace_format="COLMAP",
        input_type="geometric",
        options=pycolmap.StereoFusionOptions(max_normal_error=180),
        output_type="PLY",
    )
    assert len(read_ply_points(ws / "fused.ply")[0]) > 50


def test_dense_stage_leaves_denormals_on(hj_subset):
    """The MVS turns flush-to-zero on for speed; it must not leak: with it left on, scipy's cKDTree
    recursed until the stack overflowed on BIM samples in a later stage (a segfault)."""
    tiny = np.array([5e-324], dtype=np.float64)
    assert (tiny * 1.0)[0] != 0.0
    assert float(torch.tensor(1e-40, dtype=torch.float32) * 1.0) != 0.0
