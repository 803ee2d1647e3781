"""The model-based edge fit (align/edge_fit.py) on a ray-cast scene with a known Sim(3) error."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from bim_align.align import sim3
from bim_align.align.config import EdgeFitConfig
from bim_align.align.edge_fit import EdgeView, _view_matches, edge_samples, fit_edges
from bim_align.cameras import Camera
from bim_align.geometry import look_at

W, H, SS = 200, 150, 2  # image size and supersampling of the ray-cast "photos"


def _building() -> trimesh.Trimesh:
    """An L-shaped two-block building (10 x 6 x 4 and 4 x 6 x 7 boxes), all creases feature edges."""
    a = trimesh.creation.box((10.0, 6.0, 4.0), trimesh.transformations.translation_matrix((0, 0, 2)))
    b = trimesh.creation.box((4.0, 6.0, 7.0), trimesh.transformations.translation_matrix((7, 0, 3.5)))
    return trimesh.util.concatenate([a, b])


def _cameras(n: int = 6) -> list[Camera]:
    K = np.array([[170.0, 0, W / 2], [0, 170.0, H / 2], [0, 0, 1]])
    cams = []
    for i, ang in enumerate(np.linspace(0, 2 * np.pi, n, endpoint=False)):
        c = np.array([2 + 24 * np.cos(ang), 24 * np.sin(ang), 14.0])
        cams.append(Camera(f"{i:02d}.png", K.copy(), look_at(c, (2.0, 0.0, 2.5)), W, H))
    return cams


def _render(meshes: list[trimesh.Trimesh], cam: Camera) -> np.ndarray:
    """A grey photo: Lambert-shaded faces on a mid-grey ground-less background, box-filtered from SS x."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    normals = []
    for m in meshes:
        scene.add_triangles(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32))
        normals.append(np.asarray(m.face_normals))
    big = Camera(cam.name, cam.K * np.array([[SS], [SS], [1]]), cam.cam_from_world, W * SS, H * SS)
    u, v = np.meshgrid(np.arange(big.width) + 0.5, np.arange(big.height) + 0.5)
    o, d = big.rays(np.stack([u.ravel(), v.ravel()], 1))
    hit = scene.cast_rays(np.concatenate([o, d], 1).astype(np.float32))
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    pid = hit["primitive_ids"].numpy().astype(np.int64)
    light = np.array([0.3, 0.5, 0.81])
    shade = np.full(len(gid), 0.45)
    for g, N in enumerate(normals):
        s = (gid == g) & np.isfinite(hit["t_hit"].numpy())
        shade[s] = 0.15 + 0.8 * np.abs(N[pid[s]] @ light)
    img = shade.reshape(big.height, big.width).astype(np.float32)
    img = cv2.resize(img, (W, H), interpolation=cv2.INTER_AREA)
    return img


def _views(
    scene_meshes: list[trimesh.Trimesh], T_true: np.ndarray, cams: list[Camera], depth_of=None
) -> list[EdgeView]:
    """EdgeViews of photos of ``scene_meshes`` (world frame); the gradients as ``edge_views`` makes them."""
    out = []
    for cam in cams:
        g, sigma = _render(scene_meshes, cam), EdgeFitConfig().blur_sigma_px
        g = cv2.GaussianBlur(g, (0, 0), sigma) if sigma > 0 else g
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3) / 8.0
        out.append(EdgeView(cam, gx, gy, depth_of(cam) if depth_of else None))
    return out


def _px(T1: np.ndarray, T2: np.ndarray, V: np.ndarray, cams: list[Camera]) -> float:
    """Mean over views of the RMS image distance between the BIM's vertices placed by T1 and T2."""
    out = []
    for c in cams:
        a, _ = c.project(sim3.apply(T1, V))
        b, _ = c.project(sim3.apply(T2, V))
        out.append(np.sqrt(np.mean(np.sum((a - b) ** 2, 1))))
    return float(np.mean(out))


@pytest.fixture(scope="module")
def scene():
    bim = _building()
    T_true = sim3.perturbation(30.0, 0.5, 3.0, np.zeros(3), seed=4)  # BIM -> world, far from identity
    built = bim.copy()
    built.apply_transform(T_true)
    return bim, T_true, built, _cameras()


def _start(T_true: np.ndarray, built: trimesh.Trimesh) -> np.ndarray:
    centre = built.vertices.mean(0)
    return sim3.perturbation(0.8, 0.012, 0.1, centre, seed=7) @ T_true


def test_a_known_small_sim3_error_is_recovered_to_a_tenth_of_a_pixel(scene) -> None:
    bim, T_true, built, cams = scene
    T0 = _start(T_true, built)
    V = np.asarray(bim.vertices)
    before = _px(T0, T_true, V, cams)
    assert 1.0 < before < 4.0  # a start within the search radius, well off the truth
    T, rec = fit_edges(V, np.asarray(bim.faces), T0, _views([built], T_true, cams), EdgeFitConfig())
    assert _px(T, T_true, V, cams) < 0.1
    assert rec["cost_result"] < rec["cost_start"]
    assert rec["inlier_rms_px"] < 0.3  # the detector's own noise on these renders is about 0.2 px


def test_an_occluder_in_front_and_clutter_beside_do_not_pull_the_fit(scene) -> None:
    """A pole in front of the building and a container against it: edges the BIM does not have."""
    bim, T_true, built, cams = scene
    pole = trimesh.creation.box(
        (0.6, 0.6, 12.0), trimesh.transformations.translation_matrix((-3.0, -5.0, 6.0))
    )
    box = trimesh.creation.box((3.0, 2.5, 2.6), trimesh.transformations.translation_matrix((0.0, -4.2, 1.3)))
    clutter = [m.copy() for m in (pole, box)]
    for m in clutter:
        m.apply_transform(T_true)
    world = [built] + clutter
    import open3d as o3d

    rc = o3d.t.geometry.RaycastingScene()
    for m in world:
        rc.add_triangles(np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.uint32))

    def inv_depth(cam: Camera) -> np.ndarray:
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        o, d = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
        t = rc.cast_rays(np.concatenate([o, d], 1).astype(np.float32))["t_hit"].numpy()
        z = t * (d @ cam.R[2])
        return np.where(np.isfinite(z), 1.0 / z, 0.0).reshape(H, W).astype(np.float32)

    V = np.asarray(bim.vertices)
    T0 = _start(T_true, built)
    T, _ = fit_edges(V, np.asarray(bim.faces), T0, _views(world, T_true, cams, inv_depth), EdgeFitConfig())
    assert _px(T, T_true, V, cams) < 0.15


def test_samples_lie_on_the_feature_edges_and_never_on_vertices() -> None:
    bim = _building()
    S = edge_samples(np.asarray(bim.vertices), np.asarray(bim.faces), EdgeFitConfig(samples_per_diagonal=100))
    assert len(S.points) > 100
    assert np.allclose(np.linalg.norm(S.directions, axis=1), 1.0)
    # every sample lies on an axis-aligned box edge: two of its coordinates are on the boxes' planes
    planes = [np.array([-5, -3, 0, 3, 5, 9]), np.array([-3, 3]), np.array([0, 4, 7])]
    on = [np.isclose(S.points[:, i, None], p[None]).any(1) for i, p in enumerate(planes)]
    assert np.all(np.sum(on, axis=0) >= 2)
    d = np.min(np.linalg.norm(S.points[:, None] - np.asarray(bim.vertices)[None], axis=2), axis=1)
    assert d.min() > 1e-3


def _train_views(meshes: list[trimesh.Trimesh], cams: list[Camera]):
    from bim_align.align.views import TrainView

    return [
        TrainView(c, image=np.repeat((255 * _render(meshes, c) + 0.5).astype(np.uint8)[..., None], 3, axis=2))
        for c in cams
    ]


def _stage_inputs(bim: trimesh.Trimesh, views, verifier):
    from bim_align.align.config import TrainConfig
    from bim_align.align.refine import _StageInputs

    cfg = TrainConfig(edge_polish=True)
    return _StageInputs(
        cfg, views, np.asarray(bim.vertices), np.asarray(bim.faces), verifier, "none", False, []
    )


def test_the_edge_polish_is_kept_when_it_improves_and_its_start_handed_on_when_it_verifies_worse(
    scene,
) -> None:
    from bim_align.align.refine import _edge_polish

    bim, T_true, built, cams = scene
    V = np.asarray(bim.vertices)
    T0 = _start(T_true, built)
    views = _train_views([built], cams)
    # a verifier that prefers poses nearer the truth: the polish is applied
    x = _stage_inputs(bim, views, lambda T: {"score": -_px(T, T_true, V, cams)})
    T, rec = _edge_polish(T0, x, x.cfg)
    assert rec["outcome"] == "applied"
    assert _px(T, T_true, V, cams) < 0.15 < _px(T0, T_true, V, cams)
    assert rec["shift_px"] > 1.0 and rec["cost_result"] < rec["cost_start"]
    # a verifier that finds any move worse: the start is handed on, the record says why
    x = _stage_inputs(bim, views, lambda T: {"score": 1.0 if np.allclose(T, T0) else 0.0})
    T, rec = _edge_polish(T0, x, x.cfg)
    assert rec["outcome"].startswith("rejected (verified worse")
    assert np.array_equal(T, T0)
    # a drop the verification cannot resolve (within the stage's keep_tolerance, 0.05) does not reject it
    assert x.cfg.edge_polish_verify_tolerance is None and x.cfg.keep_tolerance == 0.05
    x = _stage_inputs(bim, views, lambda T: {"score": 1.0 if np.allclose(T, T0) else 0.97})
    T, rec = _edge_polish(T0, x, x.cfg)
    assert rec["outcome"] == "applied" and rec["verify_start"] - rec["verify_result"] == pytest.approx(0.03)
    x = _stage_inputs(bim, views, lambda T: {"score": 1.0 if np.allclose(T, T0) else 0.94})
    assert _edge_polish(T0, x, x.cfg)[1]["outcome"].startswith("rejected (verified worse")


def _half_turn(T: np.ndarray, built: trimesh.Trimesh) -> np.ndarray:
    """``T`` turned half about the world's vertical through the built building's centre."""
    c = built.vertices.mean(0)
    M = np.eye(4)
    M[:3, :3] = np.diag([-1.0, -1.0, 1.0])
    M[:3, 3] = c - M[:3, :3] @ c
    return M @ T


def test_the_edge_tie_break_takes_the_pose_whose_edges_the_photos_draw(scene) -> None:
    from bim_align.align.edge_tie import TIE_FIT, edge_tie_break

    bim, T_true, built, cams = scene
    V, F = np.asarray(bim.vertices), np.asarray(bim.faces)
    views = _views([built], T_true, cams)
    near, turned = _start(T_true, built), _half_turn(_start(T_true, built), built)
    # the verification's choice (first) was the half turn: the edges overrule it
    rec = edge_tie_break(V, F, [(7, turned), (3, near)], views, TIE_FIT, 0.03)
    assert rec["chosen"] == 3 and rec["changed"] and rec["gain"] > 0.1, rec
    costs = {r["index"]: r["cost"] for r in rec["candidates"]}
    assert costs[3] < costs[7]
    # the right one first: it stands; a lead below the required gain never overrules
    assert edge_tie_break(V, F, [(3, near), (7, turned)], views, TIE_FIT, 0.03)["changed"] is False
    held = edge_tie_break(V, F, [(7, turned), (3, near)], views, TIE_FIT, 0.99)
    assert held["chosen"] == 7 and not held["changed"]


def test_the_init_stage_breaks_a_near_tie_by_the_edges_and_says_so(scene, tmp_path) -> None:
    """``initial._edge_tie``: a verification that prefers the half turn by less than its margin, and photos."""
    from types import SimpleNamespace

    from bim_align.align.config import InitConfig, VerifyConfig
    from bim_align.align.initial import VerifiedInit, _edge_tie
    from bim_align.artifacts import SurveyArtifact

    bim, T_true, built, cams = scene
    V, F = np.asarray(bim.vertices), np.asarray(bim.faces)
    for cam in cams:
        cv2.imwrite(str(tmp_path / cam.name), (255 * _render([built], cam)).astype(np.uint8))
    near, turned = _start(T_true, built), _half_turn(_start(T_true, built), built)
    cands = [
        {"index": 0, "kind": "facade", "T": turned, "score": 1.00, "rival": True},
        {"index": 1, "kind": "facade", "T": near, "score": 0.99, "rival": True},
        {"index": 2, "kind": "facade", "T": near.copy(), "score": 0.98, "rival": True},  # same pose as 1
    ]
    ev = SimpleNamespace(centre=built.vertices.mean(0), scale=float(np.ptp(built.vertices, 0).max()))
    verifier = SimpleNamespace(evidence=ev, cfg=VerifyConfig())
    vi = VerifiedInit(turned, 0, cands, 0.01, 1)
    survey = SurveyArtifact(run_dir=str(tmp_path), image_dir=str(tmp_path))
    notes: list[str] = []
    out, rec = _edge_tie(vi, verifier, V, F, {c.name: c for c in cams}, survey, InitConfig(), notes)
    assert [r["candidate"] for r in rec["candidates"]] == [24, 25]  # the duplicate of 25 is not fitted again
    assert rec["chosen"] == 25 and out.best == 1 and np.allclose(out.T, near)
    assert out.margin == pytest.approx(0.99 - 1.00) and out.runner_up == 0
    assert len(notes) == 1 and "candidate 25" in notes[0] and "candidate 24" in notes[0]
    # a clear margin, or the switch off, or no photos: nothing is fitted
    assert (
        _edge_tie(VerifiedInit(turned, 0, cands, 0.2, 1), verifier, V, F, {}, survey, InitConfig(), [])[1]
        is None
    )
    off = InitConfig(edge_tie_break=False)
    assert _edge_tie(vi, verifier, V, F, {c.name: c for c in cams}, survey, off, [])[1] is None
    assert _edge_tie(vi, verifier, V, F, {c.name: c for c in cams}, None, InitConfig(), [])[1] is None


def test_depth_support_keeps_only_samples_with_a_surface_observed_at_their_depth() -> None:
    from bim_align.align.edge_fit import _depth_supported

    inv = np.zeros((20, 20), np.float32)
    inv[5:10, 5:10] = 1 / 10.0  # a surface observed 10 m away, nothing elsewhere
    uv = np.array([[7.5, 7.5], [11.5, 7.5], [7.5, 7.5], [16.5, 16.5]])
    z = np.array([10.1, 10.0, 14.0, 10.0])  # on it; beside it (2 px); 40 % behind it; far from it
    cfg = EdgeFitConfig(require_depth_support=True, support_tolerance=0.03, support_window_px=2)
    assert _depth_supported(inv, uv, z, np.ones(4, bool), cfg).tolist() == [True, True, False, False]
    narrow = cfg.model_copy(update={"support_window_px": 1})
    assert _depth_supported(inv, uv, z, np.ones(4, bool), narrow).tolist() == [True, False, False, False]


def test_the_edge_nearest_the_projected_sample_wins_over_a_stronger_parallel_line_beside_it() -> None:
    """A lit slab face over the shadow under it: the BIM's edge draws a weaker line than the shadow's
    border two pixels away. The fit takes the nearest strong-enough peak (``peak_ratio``), not the
    strongest, else every such edge pulls the pose towards the shadows."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    cam = Camera("a.jpg", K, np.eye(4), 100, 100)
    img = np.full((100, 100), 0.2, np.float32)
    img[:, 50:] = 0.5  # the BIM's edge: a step of 0.3 at x = 50
    img[:, 52:] = 1.0  # a parallel line two pixels on: a step of 0.5
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    ev = EdgeView(cam, gx, gy, None)
    X = np.array([[0.0, 0.0, 10.0]])  # projects to (50, 50), on the weaker step
    D = np.array([[0.0, 1.0, 0.0]])  # a vertical edge: its normal is the image's x axis
    use = np.ones(1, bool)
    _, _, near, found = _view_matches(ev, X, D, use, 3.0, EdgeFitConfig(peak_ratio=0.5))
    _, _, strong, _ = _view_matches(ev, X, D, use, 3.0, EdgeFitConfig(peak_ratio=1.0))
    assert found.all()
    assert abs(near[0]) < 0.75, near
    assert abs(abs(strong[0]) - 2.0) < 0.75, strong


def _step_edge_view(u0: float, sigma: float = 0.5) -> EdgeView:
    """A 100 x 100 photo of a vertical step edge at continuous x = ``u0`` (pixel i spans [i, i + 1)),
    blurred by a Gaussian of ``sigma`` px and box-filtered over each pixel, as a camera would see it."""
    from scipy.special import erf

    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    s = (np.arange(100 * 64) + 0.5) / 64
    profile = 0.2 + 0.25 * (1.0 + erf((s - u0) / (np.sqrt(2.0) * sigma)))
    img = np.tile(profile.reshape(100, 64).mean(1).astype(np.float32), (100, 1))
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    return EdgeView(Camera("a.jpg", K, np.eye(4), 100, 100), gx, gy, None)


def test_an_edge_between_pixel_centres_is_found_where_it_is_not_on_the_pixel_grid() -> None:
    """Pixel locking: sampled by linear interpolation, the gradient profile along a normal is piecewise
    linear with its kinks on the pixel grid, and the refined peak sticks to them (up to 0.4 px off on this
    clean edge); the default interpolation finds the edge within a few hundredths at every sub-pixel
    position, so the fit cannot slide along the grid without its cost changing."""
    errors: dict[str, list[float]] = {"default": [], "linear": []}
    for u0 in np.arange(50.0, 51.0, 0.1):
        ev = _step_edge_view(u0)
        X = np.array([[(u0 - 50.0) / 10.0, 0.0, 10.0]])  # projects onto the edge: u = 10 x + 50
        D = np.array([[0.0, 1.0, 0.0]])
        for name, cfg in (("default", EdgeFitConfig()), ("linear", EdgeFitConfig(interpolation="linear"))):
            _, _, off, found = _view_matches(ev, X, D, np.ones(1, bool), 1.5, cfg)
            assert found.all()
            errors[name].append(float(off[0]))
    assert np.max(np.abs(errors["default"])) < 0.03, errors["default"]
    assert np.max(np.abs(errors["linear"])) > 0.15, errors["linear"]  # the effect the default removes


def test_the_edges_found_are_told_apart_by_kind_and_signed_towards_the_far_side(scene) -> None:
    """``sample_kinds`` partitions the measurable samples (the fit's ``usable_samples``: all of them, or its
    silhouettes, depth jumps and creases with ``require_image_edge``); ``offsets_by_kind`` signs each found edge towards the background or the farther
    surface, so a BIM drawn too large finds its silhouettes inside it (negative)."""
    from bim_align.align.edge_fit import (
        CREASE,
        DEPTH_JUMP,
        FLUSH,
        SILHOUETTE,
        offsets_by_kind,
        sample_kinds,
        usable_samples,
    )

    bim, T_true, built, cams = scene
    V, F, cfg = np.asarray(bim.vertices), np.asarray(bim.faces), EdgeFitConfig()
    views = _views([built], T_true, cams)
    S = edge_samples(V, F, cfg)
    kinds = sample_kinds(views, S, T_true, V, F, cfg)
    edges_only = cfg.model_copy(update={"require_image_edge": True})
    usable = zip(
        usable_samples(views, S, T_true, V, F, cfg), usable_samples(views, S, T_true, V, F, edges_only)
    )
    for (kind, side), (use, use_edges) in zip(kinds, usable):
        np.testing.assert_array_equal(use, kind > 0)
        np.testing.assert_array_equal(use_edges, np.isin(kind, [SILHOUETTE, DEPTH_JUMP, CREASE]))
        assert np.all(np.abs(side[np.isin(kind, [SILHOUETTE, DEPTH_JUMP, CREASE])]) == 1.0)
        assert np.all(side[(kind == 0) | (kind == FLUSH)] == 0.0)
    codes = np.concatenate([k for k, _ in kinds])
    assert all(
        (codes == c).sum() > 50 for c in (SILHOUETTE, DEPTH_JUMP, CREASE)
    )  # the tall block hides the low one
    at_truth = offsets_by_kind(views, S, T_true, V, F, cfg, 1.5)
    assert abs(np.median(at_truth["silhouette"])) < 0.1
    centre = built.vertices.mean(0)
    larger = sim3.sim3_matrix(1.01, np.eye(3), centre - 1.01 * centre) @ T_true
    assert np.median(offsets_by_kind(views, S, larger, V, F, cfg, 1.5)["silhouette"]) < -0.15
