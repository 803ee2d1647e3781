"""Overlays on a visibly distorted photo: edges drawn through the lens model, out to the photo's border."""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from bim_align.cameras import Camera
from bim_align.evaluate.config import EvaluateConfig
from bim_align.evaluate.edges import DepthBuffer, feature_edges
from bim_align.evaluate.overlays import overlay_view

K = np.array([[400.0, 0, 160], [0, 400.0, 120], [0, 0, 1]])
DIST = [-0.15, 0.0, 0.0, 0.0]


def test_edges_beyond_the_pinhole_image_are_drawn_where_the_lens_puts_them():
    cam = Camera("d.jpg", K, np.eye(4), 320, 240, "OPENCV", [400.0, 400.0, 160.0, 120.0] + DIST)
    # the box's left edge (x = -2.04 at z = 5) is at pinhole u = -3: outside the pinhole image of K,
    # inside the photo (barrel distortion pulls it to u = 1.2)
    box = trimesh.creation.box(bounds=[[-2.0375, -0.5, 5.0], [-1.0, 0.5, 6.0]])
    cfg = EvaluateConfig()
    ov = overlay_view(
        np.zeros((240, 320, 3), np.uint8),
        cam,
        feature_edges(box, cfg.edge_angle_deg),
        DepthBuffer.of(box),
        cfg,
        color=(255, 255, 255),
    )
    drawn = ov.image.max(axis=2) > 60
    edge = np.c_[np.full(41, -2.0375), np.linspace(-0.45, 0.45, 41), np.full(41, 5.0)]
    ref = cv2.projectPoints(edge, np.zeros(3), np.zeros(3), K, np.asarray(DIST))[0].reshape(-1, 2)
    assert (ref[:, 0] > 0.5).all() and (cam.project(edge)[0][:, 0] < -2).all()
    ys, xs = np.nonzero(drawn)
    d = np.min(np.hypot(xs[None] + 0.5 - ref[:, :1], ys[None] + 0.5 - ref[:, 1:]), axis=1)
    assert np.mean(d < 1.0) > 0.9  # the edge is drawn along its lens-model position
    # and the front face's top edge follows the lens model's curve
    top = np.c_[np.linspace(-1.9, -1.1, 9), np.full(9, -0.5), np.full(9, 5.0)]
    ref_top = cv2.projectPoints(top, np.zeros(3), np.zeros(3), K, np.asarray(DIST))[0].reshape(-1, 2)
    dt = np.min(np.hypot(xs[None] + 0.5 - ref_top[:, :1], ys[None] + 0.5 - ref_top[:, 1:]), axis=1)
    assert (dt < 1.0).all()
