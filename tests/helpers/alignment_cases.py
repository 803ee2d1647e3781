"""Alignment cases for the verification and confidence tests: a generator site seen by its survey
cameras without rendering photos (the observed depth is the site mesh ray cast at low resolution).

``site_case(seed)`` gives the BIM mesh in its own frame, the cameras, observed z-depth maps and the
building cloud in a random similarity "SfM" frame, the ground plane there and the true BIM -> SfM
similarity. Variants make the hard cases of issue 13: the up axis dropped, a basement in the BIM.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bim_align.align import sim3
from bim_align.cameras import Camera
from helpers.geometry import look_at_camera


@dataclass
class Case:
    vertices: np.ndarray
    """BIM mesh in the BIM frame and units."""
    faces: np.ndarray
    cameras: dict[str, Camera]
    """SfM-frame cameras (320 x 240)."""
    depth: dict[str, np.ndarray]
    """Observed z-depth per camera (SfM units, 0 = nothing), at half resolution."""
    building: np.ndarray
    """[N,3] the building cloud (visible as-built building surface, noisy), SfM frame."""
    ground: np.ndarray
    """Ground plane (a, b, c, d) in the SfM frame, normal up."""
    T_true: np.ndarray
    """BIM -> SfM similarity."""
    up_axis: str
    """The BIM's true up axis."""
    seed: int


def _cast(scene, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    ans = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], 1).astype(np.float32)))
    t = ans["t_hit"].numpy().astype(np.float64)
    return t, np.where(np.isfinite(t), ans["primitive_ids"].numpy().astype(np.int64), 0)


def site_case(
    seed: int,
    n_images: int = 24,
    frame_seed: int | None = None,
    basement: float = 0.0,
    noise: float = 0.003,
    unbuilt: bool = False,
) -> Case:
    """Generator site ``seed`` with its survey cameras; ``basement`` > 0 adds a box below the ground
    to the BIM (not to the site), that much wider than the footprint on every side (metres), 4 m deep;
    ``unbuilt`` stacks a copy of the building on its top in the BIM (floors not built yet)."""
    import open3d as o3d

    from bim_align.synthetic.building import box_mesh
    from bim_align.synthetic.site import LABEL_IDS, make_site
    from bim_align.synthetic.trajectory import intrinsics, survey_poses

    site = make_site(seed)
    bv, bf, _ = site.building.mesh()
    if basement > 0:
        lo, hi = bv.min(0), bv.max(0)
        v, f = box_mesh(np.r_[lo[:2] - basement, -4.0], np.r_[hi[:2] + basement, -0.05])
        bf = np.vstack([bf, f + len(bv)])
        bv = np.vstack([bv, v])
    if unbuilt:
        h = float(bv[:, 2].max() - bv[:, 2].min())
        bf = np.vstack([bf, bf + len(bv)])
        bv = np.vstack([bv, bv + [0.0, 0.0, h]])
    bim_v = bv @ site.B_from_D[:3, :3].T + site.B_from_D[:3, 3]
    D_from_W = np.linalg.inv(site.W_from_D)
    rng = np.random.default_rng(seed)
    K = intrinsics(320, 240, 60.0)
    vfov = 2 * np.degrees(np.arctan(0.5 * 240 / K[1, 1]))
    lo, hi = site.asbuilt_vertices.min(0), site.asbuilt_vertices.max(0)
    poses = survey_poses(
        rng, n_images, 0.5 * (lo + hi), 0.5 * float(np.linalg.norm(hi - lo)), vfov, 0.875, 38.0, 12.0
    )
    fr = np.random.default_rng(1000 + seed if frame_seed is None else frame_seed)
    S = sim3.sim3_matrix(
        np.exp(fr.uniform(-1.5, 1.5)), sim3.project_to_so3(fr.normal(size=(3, 3))), fr.normal(size=3) * 5
    )
    s = sim3.decompose_sim3(S)[0]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(site.to_world(site.vertices).astype(np.float32)),
        o3d.core.Tensor(site.faces.astype(np.uint32)),
    )
    building_id = LABEL_IDS["building"]
    cams, depth, pts = {}, {}, []
    for i, P in enumerate(poses):
        world_cam = Camera(f"{i:04d}.jpg", K.copy(), P @ D_from_W, 320, 240)
        half = world_cam.scaled(0.5)
        u, v = np.meshgrid(np.arange(half.width) + 0.5, np.arange(half.height) + 0.5)
        o, d = half.rays(np.stack([u.ravel(), v.ravel()], 1))
        t, pid = _cast(scene, o, d)
        hit = np.isfinite(t)
        t = np.where(hit, t * (1 + rng.normal(0, noise, len(t))), 0.0)
        z = t * (d @ half.R[2])
        on_b = hit & (site.face_label[np.maximum(pid, 0)] == building_id)
        pts.append(o[on_b] + d[on_b] * t[on_b, None])
        cam = sim3.transform_camera(world_cam, S)
        cams[cam.name] = cam
        depth[cam.name] = (z * s).reshape(half.height, half.width).astype(np.float32)
    A = np.vstack(pts)
    A = A[rng.choice(len(A), min(len(A), 40000), replace=False)]
    n = sim3.apply_rotation(S, np.array([[0.0, 0.0, 1.0]]))[0]
    g0 = sim3.apply(S, site.to_world(np.zeros((1, 3)))[0])  # the design frame's ground, z = 0
    ground = np.r_[n, -n @ g0]
    return Case(
        bim_v, bf, cams, depth, sim3.apply(S, A), ground, S @ site.bim_to_world, site.up_axis.lower(), seed
    )


def turned(T: np.ndarray, deg: float, axis: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """``T`` followed by a rotation of ``deg`` degrees about ``axis`` through ``centre`` (SfM frame)."""
    from scipy.spatial.transform import Rotation

    a = np.asarray(axis, float) / np.linalg.norm(axis)
    R = Rotation.from_rotvec(np.radians(deg) * a).as_matrix()
    M = sim3.sim3_matrix(1.0, R, centre - R @ centre)
    return M @ T


def facade_case(n_views: int = 10, seed: int = 0) -> Case:
    """A facade-only BIM (one-sided surface with window recesses and a plinth, normals towards the street)
    on a ground plane, seen by cameras in front of it. Metres, z-up world = SfM frame; the BIM in cm,
    z-up, far from the origin. Front and back have the same footprints."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    W, H, n = 24.0, 13.0, 4
    xs = np.linspace(-W / 2, W / 2, 6 * n + 1)
    zs = np.linspace(0.0, H, 4 * n + 1)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    Y = np.zeros_like(X)
    # recesses: windows pushed back 0.4 m on an irregular pattern (no symmetry to hide behind)
    win = (rng.random(X.shape) < 0.35) & (Z > 1.5) & (Z < H - 1.0)
    Y[win] = 0.4
    V = np.stack([X, Y, Z], -1).reshape(-1, 3)
    idx = np.arange(V.shape[0]).reshape(X.shape)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    # wound so the normals point to -y (the street side, where the cameras are)
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    n0 = np.cross(V[F[0, 1]] - V[F[0, 0]], V[F[0, 2]] - V[F[0, 0]])
    if n0[1] > 0:
        F = F[:, ::-1]
    g = 60.0
    GV = np.array([[-g, -g, 0.0], [g, -g, 0.0], [g, g, 0.0], [-g, g, 0.0]])
    GF = np.array([[0, 1, 2], [0, 2, 3]])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.vstack([V, GV]).astype(np.float32)),
        o3d.core.Tensor(np.vstack([F, GF + len(V)]).astype(np.uint32)),
    )
    from bim_align.synthetic.trajectory import intrinsics

    f = intrinsics(320, 240, 60.0)[0, 0]
    cams, depth, pts = {}, {}, []
    target = np.array([0.0, 0.0, H / 2])
    for i, phi in enumerate(np.linspace(-50, 50, n_views)):
        c = np.array([28 * np.sin(np.radians(phi)), -28 * np.cos(np.radians(phi)), 8.0 + 4 * (i % 2)])
        cam = look_at_camera(f"{i:04d}.jpg", c, target, f, 320, 240)
        half = cam.scaled(0.5)
        u, v = np.meshgrid(np.arange(half.width) + 0.5, np.arange(half.height) + 0.5)
        o, dirs = half.rays(np.stack([u.ravel(), v.ravel()], 1))
        t, pid = _cast(scene, o, dirs)
        hit = np.isfinite(t)
        t = np.where(hit, t, 0.0)
        depth[cam.name] = (t * (dirs @ half.R[2])).reshape(half.height, half.width).astype(np.float32)
        on_f = hit & (pid < len(F))
        pts.append(o[on_f] + dirs[on_f] * t[on_f, None])
        cams[cam.name] = cam
    bim_from_world = sim3.sim3_matrix(100.0, np.eye(3), [3.1e6, 4.2e6, 1.5e4])
    return Case(
        sim3.apply(bim_from_world, V),
        F,
        cams,
        depth,
        np.vstack(pts),
        np.array([0.0, 0.0, 1.0, 0.0]),
        sim3.invert_sim3(bim_from_world),
        "z",
        seed,
    )


def write_run(case: Case, root, units: str = "cm", up_axis: str | None = None, images: bool = True) -> dict:
    """Lay ``case`` out as a run folder (sfm/ text model, dense/depth, dense/building.ply, bim/) and return
    the artifacts the alignment stages take: bim, building, recon, survey, priors (no masks, no depth)."""
    from pathlib import Path

    import cv2
    import open3d as o3d
    import trimesh

    from bim_align.artifacts import (
        BuildingCloudArtifact,
        PriorsArtifact,
        ReconstructionArtifact,
        SurveyArtifact,
    )
    from bim_align.io.bim import load_bim
    from bim_align.io.config import BimConfig
    from bim_align.priors.synthetic_inputs import write_colmap_text
    from bim_align.run_folder import RunFolder

    root = Path(root)
    run = RunFolder(root / "run")
    full = {n: np.zeros((c.height, c.width), np.float32) for n, c in case.cameras.items()}
    write_colmap_text(run.sfm_dir, case.cameras, np.zeros((0, 3)), full)
    (run.dense_dir / "depth").mkdir(parents=True, exist_ok=True)
    for name, z in case.depth.items():
        np.save(run.dense_dir / "depth" / f"{Path(name).stem}.npy", z)
    o3d.io.write_point_cloud(
        str(run.building_ply), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(case.building))
    )
    src = root / "src"
    src.mkdir(parents=True, exist_ok=True)
    (src / "bim.obj").write_text(
        trimesh.exchange.obj.export_obj(
            trimesh.Trimesh(case.vertices, case.faces, process=False), include_normals=False
        )
    )
    bim = load_bim([str(src / "bim.obj")], BimConfig(units=units, up_axis=up_axis), run)
    building = BuildingCloudArtifact(
        run_dir=str(run.root), n_points=len(case.building), ground_plane=[float(x) for x in case.ground]
    )
    building.add_file("building", run.building_ply)
    img_dir = root / "images"
    img_dir.mkdir(exist_ok=True)
    if images:
        for name, cam in case.cameras.items():
            cv2.imwrite(str(img_dir / name), np.full((cam.height, cam.width, 3), 128, np.uint8))
    return {
        "run": run,
        "bim": bim,
        "building": building,
        "recon": ReconstructionArtifact(
            run_dir=str(run.root), registered=len(case.cameras), total=len(case.cameras)
        ),
        "survey": SurveyArtifact(run_dir=str(run.root), image_dir=str(img_dir)),
        "priors": PriorsArtifact(run_dir=str(run.root)),
    }
