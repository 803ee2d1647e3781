"""The metrics on visibly distorted cameras: correspondences are raw-photo pixels, projected through the lens."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers.geometry import look_at_camera

from bim_align.align import sim3
from bim_align.cameras import Camera
from bim_align.evaluate.metrics import MeshRaycaster, stage_metrics
from bim_align.io.correspondences import Correspondence

ALPHA = 0.1  # BIM in millimetres
BIM_TO_SFM = sim3.sim3_matrix(0.001, np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]), [-300.0, 120.0, 0.0])
# (model, extra COLMAP params, OpenCV k1 k2 p1 p2 [k3 k4 k5 k6]): the photo pixels come from
# cv2.projectPoints, independent of pycolmap.
LENSES = {
    "OPENCV": ([-0.15, 0.0, 0.0, 0.0], [-0.15, 0.0, 0.0, 0.0]),
    "FULL_OPENCV": (
        [-0.15, 0.03, 1e-3, -1e-3, 0.01, 0.05, 0.01, 0.002],
        [-0.15, 0.03, 1e-3, -1e-3, 0.01, 0.05, 0.01, 0.002],
    ),
    "RADIAL": ([-0.15, 0.03], [-0.15, 0.03, 0.0, 0.0]),
}


def wall_bim() -> tuple[np.ndarray, np.ndarray]:
    """A wall 40 m x 20 m in the SfM plane x = 0, in BIM millimetres."""
    Vs = np.array([[0.0, -20, 0], [0, 20, 0], [0, 20, 20], [0, -20, 20]])
    return sim3.apply(sim3.invert_sim3(BIM_TO_SFM), Vs), np.array([[0, 1, 2], [0, 2, 3]])


def distorted_survey(model: str) -> tuple[dict[str, Camera], list[Correspondence]]:
    extra, coeffs = LENSES[model]
    rng = np.random.default_rng(0)
    cams, corr = {}, []
    for i, y in enumerate([-8.0, 0.0, 8.0]):
        pin = look_at_camera(f"{i}.jpg", [25.0, y, 8.0], [0.0, 0.7 * y, 9.0], f=400.0, width=320, height=240)
        K = pin.K
        fxy = [K[0, 0], K[1, 1]] if model != "RADIAL" else [K[0, 0]]
        cam = Camera(pin.name, K, pin.cam_from_world, 320, 240, model, fxy + [K[0, 2], K[1, 2]] + extra)
        # wall points whose distorted pixel lies in the photo, spread to its corners
        X = np.c_[np.zeros(400), rng.uniform(-20, 20, 400), rng.uniform(0, 20, 400)]
        rvec = cv2.Rodrigues(cam.R)[0]
        uv = cv2.projectPoints(X, rvec, cam.t, K, np.asarray(coeffs, float))[0].reshape(-1, 2)
        inside = (uv[:, 0] > 2) & (uv[:, 0] < 318) & (uv[:, 1] > 2) & (uv[:, 1] < 238)
        Xb = sim3.apply(sim3.invert_sim3(BIM_TO_SFM), X[inside][:12])
        corr += [
            Correspondence(image=cam.name, pixel=p.tolist(), bim=x.tolist())
            for p, x in zip(uv[inside][:12], Xb)
        ]
        cams[cam.name] = cam
    return cams, corr


@pytest.mark.parametrize("model", sorted(LENSES))
def test_metrics_project_through_the_lens_model(model):
    cams, corr = distorted_survey(model)
    V, F = wall_bim()
    ray = MeshRaycaster(V, F)
    m = stage_metrics(BIM_TO_SFM, cams, corr, ray, ALPHA)
    assert m.n_points == 36 and m.n_behind_camera == 0 and m.n_ray_misses == 0
    assert m.rmse_px["mean"] < 0.1 and max(m.per_image_px.values()) < 0.1
    assert m.rmse_cm["mean"] < 0.1  # the photo pixels' rays hit the annotated BIM points
    # the same points through a pinhole model of the same K (the metric before the lens) are off
    pin = {n: c.pinhole() for n, c in cams.items()}
    p = stage_metrics(BIM_TO_SFM, pin, corr, ray, ALPHA)
    assert p.rmse_px["mean"] > 1.0 and p.rmse_cm["mean"] > 1.0
