"""Slow: pycolmap SfM (CPU) registers every photo of the quick surveys with sub-pixel error."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from bim_align.config import resolve_config
from bim_align.geometry import transform_points, umeyama
from bim_align.synthetic import load_survey
from bim_align.synthetic.generate import generate_survey


def _sfm(image_dir: Path, work: Path):
    db = work / "database.db"
    pycolmap.extract_features(
        db,
        image_dir,
        camera_mode=pycolmap.CameraMode.SINGLE,
        extraction_options=pycolmap.FeatureExtractionOptions(num_threads=2),
        device=pycolmap.Device.cpu,
    )
    pycolmap.match_exhaustive(
        db, matching_options=pycolmap.FeatureMatchingOptions(num_threads=2), device=pycolmap.Device.cpu
    )
    sparse = work / "sparse"
    sparse.mkdir()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = 2
    recs = pycolmap.incremental_mapping(db, image_dir, sparse, options=opts)
    assert recs, "SfM produced no model"
    return max(recs.values(), key=lambda r: r.num_reg_images())


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quick_survey_registers_every_image(tmp_path, seed):
    out = tmp_path / "survey"
    generate_survey(out, seed=seed, cfg=resolve_config("quick", None).synth, preset="quick")
    s = load_survey(out)
    work = tmp_path / "sfm"
    work.mkdir()
    rec = _sfm(s.images_dir, work)
    n_reg = rec.num_reg_images()
    mre = rec.compute_mean_reprojection_error()
    print(
        f"seed {seed}: registered {n_reg}/{len(s.cameras)}, mean reprojection {mre:.3f} px, "
        f"{rec.num_points3D()} points"
    )
    assert n_reg == len(s.cameras)
    assert mre < 1.0
    # The SfM cameras agree with the ground truth up to one similarity (centres fit to a small
    # fraction of the orbit radius).
    names = sorted(s.cameras)
    sfm_c = {img.name: img.projection_center() for img in rec.images.values() if img.has_pose}
    src = np.array([sfm_c[n] for n in names])
    dst = np.array([s.cameras[n].center for n in names])
    resid = np.linalg.norm(transform_points(umeyama(src, dst), src) - dst, axis=1)
    radius = np.linalg.norm(dst - dst.mean(0), axis=1).mean()
    assert resid.max() < 0.01 * radius, resid.max() / radius
