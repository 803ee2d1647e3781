"""Pinhole cameras in the OpenCV/COLMAP convention (x right, y down, z forward).

``cam_from_world`` is a 4x4 rigid transform; pixel centres sit at +0.5 (the pixel (0, 0) covers
[0, 1) x [0, 1)), as in COLMAP. Distortion is carried (``model``/``params``) but the geometry
functions here are pinhole: images are undistorted before they reach the renderer.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Camera:
    name: str
    """Image file name."""
    K: np.ndarray
    """3x3 intrinsics."""
    cam_from_world: np.ndarray
    """4x4 rigid transform, world -> camera."""
    width: int
    height: int
    model: str = "PINHOLE"
    params: list[float] = field(default_factory=list)
    """COLMAP camera parameters (for the distortion of non-pinhole models)."""

    @property
    def R(self) -> np.ndarray:
        return self.cam_from_world[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.cam_from_world[:3, 3]

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    def world_to_cam(self, X: np.ndarray) -> np.ndarray:
        X = np.asarray(X, dtype=np.float64).reshape(-1, 3)
        return X @ self.R.T + self.t

    def project(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points [N,3] -> (pixels [N,2], depth z [N])."""
        Xc = self.world_to_cam(X)
        z = Xc[:, 2]
        uvw = Xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, z

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels [N,2] -> (origins [N,3], unit directions [N,3]) in world coordinates."""
        pixels = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        uv1 = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=1)
        d_cam = uv1 @ np.linalg.inv(self.K).T
        d = d_cam @ self.R  # R^T d_cam, row form
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return np.repeat(self.center[None], len(pixels), axis=0), d

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by ``factor`` (pixel-centre convention kept)."""
        K = self.K.copy()
        K[0, :] *= factor
        K[1, :] *= factor
        return Camera(self.name, K, self.cam_from_world.copy(), max(1, round(self.width * factor)),
                      max(1, round(self.height * factor)), self.model, list(self.params))

    def to_json(self) -> dict:
        return {"name": self.name, "K": self.K.tolist(), "cam_from_world": self.cam_from_world.tolist(),
                "width": self.width, "height": self.height, "model": self.model, "params": list(self.params)}

    @classmethod
    def from_json(cls, d: dict) -> Camera:
        return cls(d["name"], np.asarray(d["K"], dtype=np.float64), np.asarray(d["cam_from_world"], dtype=np.float64),
                   int(d["width"]), int(d["height"]), d.get("model", "PINHOLE"), list(d.get("params", [])))
