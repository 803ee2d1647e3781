"""Reading a synthetic survey folder back (``load_survey``): paths, cameras and ground truth."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from bim_align.cameras import Camera
from bim_align.errors import InputError


@dataclass
class SyntheticSurvey:
    root: Path
    images_dir: Path
    bim_path: Path
    bim_elements_path: Path
    bim_to_world: np.ndarray
    """4x4 similarity, x_w = s R x_b + t (s = metres per BIM unit)."""
    alpha: float
    """Centimetres per BIM unit."""
    units: str
    up_axis: str
    cameras: dict[str, Camera]
    """Ground-truth cameras in the metric Z-up world frame, by image name."""
    label_names: dict[int, str]
    correspondences_path: Path
    asbuilt_mesh_path: Path
    site_mesh_path: Path
    seed: int
    preset: str
    site: dict
    """The whole site.json."""

    @property
    def image_names(self) -> list[str]:
        return sorted(self.cameras)

    def label_id(self, name: str) -> int:
        for k, v in self.label_names.items():
            if v == name:
                return k
        raise KeyError(name)

    def _stem(self, name: str) -> str:
        return Path(name).stem

    def labels(self, name: str) -> np.ndarray:
        """Per-pixel class ids [H,W] uint8 of image ``name`` (file name or stem)."""
        p = self.root / "labels" / f"{self._stem(name)}.png"
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(f"label image {p} is missing or unreadable; regenerate the survey")
        return img

    def depth(self, name: str) -> np.ndarray:
        """Ground-truth z-depth [H,W] float32 in metres (0 where the ray hits nothing)."""
        p = self.root / "depth" / f"{self._stem(name)}.npy"
        if not p.is_file():
            raise InputError(f"depth map {p} is missing; regenerate the survey")
        return np.load(p)

    def correspondences(self) -> dict:
        return json.loads(self.correspondences_path.read_text())

    def bim_elements(self) -> dict:
        return json.loads(self.bim_elements_path.read_text())


def load_survey(root: str | Path) -> SyntheticSurvey:
    """Open a folder written by ``generate_survey``."""
    root = Path(root)
    site_p, cams_p = root / "site.json", root / "cameras.json"
    if not site_p.is_file() or not cams_p.is_file():
        raise InputError(
            f"{root} is not a synthetic survey (site.json or cameras.json missing); "
            "write one with `bim-align synth --out DIR`"
        )
    site = json.loads(site_p.read_text())
    cams = [Camera.from_json(c) for c in json.loads(cams_p.read_text())["cameras"]]
    return SyntheticSurvey(
        # Zoo surveys keep the BIM in bim/ (no site.json beside it, as a user's file has none).
        root=root,
        images_dir=root / "images",
        bim_path=root / site.get("bim_file", "bim.obj"),
        bim_elements_path=root / site.get("bim_elements_file", "bim_elements.json"),
        bim_to_world=np.asarray(site["bim_to_world"], dtype=np.float64),
        alpha=float(site["alpha_cm_per_bim_unit"]),
        units=site["units"],
        up_axis=site["up_axis"],
        cameras={c.name: c for c in cams},
        label_names={int(k): v for k, v in site["label_names"].items()},
        correspondences_path=root / "correspondences.json",
        asbuilt_mesh_path=root / "asbuilt_building.ply",
        site_mesh_path=root / "site_mesh.ply",
        seed=int(site["seed"]),
        preset=str(site["preset"]),
        site=site,
    )
