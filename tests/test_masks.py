"""M1 by ray casting the aligned BIM, M2 by instance overlap, the projected-cloud M0."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from test_priors_helpers import BUILDING, TREE, make_scene

from bim_align.geometry import transform_points
from bim_align.io.colmap import read_sparse_model
from bim_align.priors.masks import (
    MeshMaskRenderer,
    iou,
    read_mask,
    refine_with_instances,
    refine_with_labels,
    write_mask,
)
from bim_align.priors.segmentation import ProjectedCloudSegmenter
from bim_align.priors.stage import read_points


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("masks_scene"), n_views=4)


def test_m1_ray_cast_of_the_aligned_bim_matches_the_building_silhouette(scene):
    bim = trimesh.load(scene.root / "bim" / "bim.ply", process=False)
    r = MeshMaskRenderer(transform_points(scene.bim_to_world, bim.vertices), bim.faces)
    for name, cam in scene.cameras.items():
        m1 = r.mask(cam)
        lab = scene.labels[name]
        # M1 ignores occluders: it equals building + the tree pixels in front of the building
        silhouette = (lab == BUILDING) | ((lab == TREE) & m1)
        assert iou(m1, silhouette) > 0.99
        assert (m1 & (lab == BUILDING)).sum() == (lab == BUILDING).sum()
        hit, z = r.hits(cam)
        assert np.array_equal(hit, m1)
        zz = scene.depth[name][lab == BUILDING]
        assert np.allclose(z[lab == BUILDING], zz, rtol=1e-4)
    # a wrong alignment is visibly worse (the test would catch an ignored matrix)
    T = scene.bim_to_world.copy()
    T[:3, 3] += [1.5, 0, 0]
    r2 = MeshMaskRenderer(transform_points(T, bim.vertices), bim.faces)
    name = next(iter(scene.cameras))
    assert iou(r2.mask(scene.cameras[name]), scene.labels[name] == BUILDING) < 0.85


def test_m2_keeps_instances_more_than_beta_inside_m1():
    m1 = np.zeros((10, 10), bool)
    m1[:, :5] = True
    inside_95 = np.zeros_like(m1)
    inside_95[0:4, 0:5] = True  # 20 px inside
    inside_95[0, 5] = True  # 1 outside: 20/21 = 0.952
    inside_85 = np.zeros_like(m1)
    inside_85[5:10, 1:5] = True  # 20 inside
    inside_85[5:9, 5] = True  # 4 outside: 20/24 = 0.83
    m2, kept = refine_with_instances(m1, [inside_95, inside_85], beta=0.9)
    assert kept == 1 and m2[0, 5] and not m2[5, 5] and m2[m1].all()
    labels = np.zeros((10, 10), np.int64)
    labels[inside_95] = 1
    labels[inside_85] = 2
    labels[~(inside_95 | inside_85)] = 3
    m2l, kept_l = refine_with_labels(m1, labels, beta=0.9)
    full, _ = refine_with_instances(m1, [labels == i for i in range(4)], beta=0.9)
    assert np.array_equal(m2l, full) and kept_l == 1


def test_mask_png_roundtrip(tmp_path):
    m = np.random.default_rng(0).random((7, 9)) > 0.5
    write_mask(tmp_path / "a.png", m)
    assert np.array_equal(read_mask(tmp_path / "a.png"), m)
    import cv2

    assert set(np.unique(cv2.imread(str(tmp_path / "a.png"), cv2.IMREAD_GRAYSCALE))) <= {0, 255}


def test_projected_cloud_m0_finds_the_building_and_hides_what_is_in_front(scene):
    sparse = read_sparse_model(scene.root / "sfm")
    seg = ProjectedCloudSegmenter(
        read_points(scene.root / "dense" / "building.ply"),
        read_points(scene.root / "dense" / "dense.ply"),
        sparse.cameras,
    )
    no_occ = ProjectedCloudSegmenter(read_points(scene.root / "dense" / "building.ply"), None, sparse.cameras)
    ious, tree_fp, tree_fp_no_occ = [], [], []
    for name in scene.cameras:
        img = np.zeros((120, 160, 3), np.uint8)
        lab = scene.labels[name]
        m0 = seg.segment(img, name)
        ious.append(iou(m0, lab == BUILDING))
        tree = lab == TREE
        tree_fp.append((m0 & tree).sum() / max(tree.sum(), 1))
        tree_fp_no_occ.append((no_occ.segment(img, name) & tree).sum() / max(tree.sum(), 1))
    assert min(ious) > 0.85, ious
    # the dense cloud's z-buffer removes most of the tree that stands in front of the building
    assert np.mean(tree_fp) < 0.5 * np.mean(tree_fp_no_occ), (tree_fp, tree_fp_no_occ)
    # an image of another size gets a scaled camera, and the mask follows
    big = seg.segment(np.zeros((240, 320, 3), np.uint8), name)
    assert big.shape == (240, 320)
    small = big.reshape(120, 2, 160, 2).mean(axis=(1, 3)) > 0.5
    assert iou(small, lab == BUILDING) > 0.8


def test_distorted_cameras_get_masks_on_the_photo_grid():
    from bim_align.cameras import Camera
    from bim_align.priors.distortion import pinhole_pixels, pinhole_to_photo

    K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])
    cam = Camera("d.jpg", K, np.eye(4), 160, 120, "SIMPLE_RADIAL", [200.0, 80.0, 60.0, -0.08])
    rng = np.random.default_rng(0)
    p = rng.uniform([0, 0], [160, 120], (50, 2))
    x = (p - [80, 60]) / 200  # forward SIMPLE_RADIAL: x_d = x (1 + k r^2)
    xd = x * (1 - 0.08 * (x**2).sum(1, keepdims=True))
    assert np.allclose(pinhole_pixels(xd * 200 + [80, 60], cam), p, atol=1e-3)
    # a pinhole-image map resampled onto the photo: barrel distortion pulls the corners inwards
    ramp = np.tile((np.arange(160) + 0.5).astype(np.float32), (120, 1))
    photo = pinhole_to_photo(ramp, cam, nearest=False)
    g = pinhole_pixels(np.array([[0.5, 0.5]]), cam)[0]
    assert g[0] < 0 and g[1] < 0  # the photo's corner sees further out than the pinhole image reaches
    assert photo[0, 0] == 0 and abs(photo[60, 80] - 80.5) < 0.01  # outside: 0; the centre stays
    assert abs(photo[60, 20] - pinhole_pixels(np.array([[20.5, 60.5]]), cam)[0, 0]) < 0.01
    pin = Camera("p.jpg", K, np.eye(4), 160, 120)
    assert pinhole_to_photo(ramp, pin) is ramp
