"""Slow: the 8 full-resolution Herz-Jesu-P8 photos (3072x2048) through SfM with the default options:
every camera centre within 2 cm of the laser-registered truth after a similarity (issue 16)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bim_align.cameras import Camera
from bim_align.io.colmap import read_sparse_model
from bim_align.io.images import scan_survey
from bim_align.reconstruct.config import SfmConfig
from bim_align.reconstruct.quality import camera_center_errors
from bim_align.reconstruct.sfm import run_sfm
from bim_align.run_folder import RunFolder

pytestmark = pytest.mark.slow

FULL = "real/herz-jesus-p8/full"


def _gt(root: Path) -> dict[str, Camera]:
    out = {}
    for n, d in json.loads((root / "gt_cameras.json").read_text())["images"].items():
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = d["R"], d["t"]
        out[n] = Camera(n, np.array(d["K"], float), T, d["width"], d["height"])
    return out


def test_full_resolution_herz_jesu_within_2cm(shared_data: Path, tmp_path: Path):
    src = shared_data / FULL
    if not src.is_dir():
        pytest.skip(f"{src} not present")
    run = RunFolder(tmp_path / "run")
    recon = run_sfm(scan_survey(src / "images", run.root), SfmConfig(), run)
    assert recon.registered == recon.total == 8
    cam = recon.summary["cameras"]
    # One camera (no EXIF: grouped by size), SIFT without upsampling at this size (1.15 GB, not 3.8 GB).
    assert len(cam) == 1 and cam[0]["images"] == 8 and cam[0]["sift_first_octave"] == 0
    _, errs = camera_center_errors(read_sparse_model(run.sfm_dir).cameras, _gt(src))
    print(f"full-res Herz-Jesu: {recon.summary}, centre errors {errs}")
    assert max(errs.values()) < 0.02, errs  # metres (measured: 6.2 mm)
