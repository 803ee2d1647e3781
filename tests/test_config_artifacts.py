"""Configs, presets and artifacts: validation, documentation and JSON round trips."""

from __future__ import annotations

import json

import pytest

from bim_align import artifacts as A
from bim_align.config import PRESET_NAMES, PipelineConfig, preset, resolve_config
from bim_align.configbase import StageConfig
from bim_align.errors import InputError


def _all_configs(model: type[StageConfig]):
    yield model
    for f in model.model_fields.values():
        t = f.annotation
        if isinstance(t, type) and issubclass(t, StageConfig):
            yield from _all_configs(t)


def test_every_config_field_is_documented():
    for model in _all_configs(PipelineConfig):
        for name, f in model.model_fields.items():
            assert f.description, f"{model.__name__}.{name} has no docstring"


def test_paper_preset_has_the_papers_numbers():
    p = preset("paper")
    assert (p.coarse.n_points, p.coarse.views_per_step, p.coarse.iterations) == (500_000, 20, 500)
    assert (p.coarse.lr_start, p.coarse.lr_end) == (1e-1, 1e-2)
    assert (p.fine.n_points, p.fine.views_per_step, p.fine.iterations) == (500_000, 1, 30_000)
    assert (p.fine.lr_start, p.fine.lr_end) == (1e-3, 1e-4)
    assert p.priors.beta == 0.9
    assert p.coarse.mask == "M0" and p.fine.mask == "M3"
    assert p.coarse.lambda_dssim == 0.2


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_round_trip(name):
    p = preset(name)
    assert PipelineConfig.model_validate_json(p.model_dump_json()) == p


def test_config_file_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("coarse:\n  iterations: 7\nseed: 3\n")
    c = resolve_config("quick", f)
    assert c.coarse.iterations == 7 and c.seed == 3 and c.preset == "quick"
    j = tmp_path / "c.json"
    j.write_text(json.dumps({"fine": {"views_per_step": 3}}))
    assert resolve_config("default", j).fine.views_per_step == 3


def test_bad_config_is_an_input_error(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("coarse:\n  no_such_knob: 1\n")
    with pytest.raises(InputError, match="bad.yaml"):
        resolve_config("quick", f)
    with pytest.raises(InputError):
        preset("nope")
    with pytest.raises(InputError, match="does not exist"):
        resolve_config("quick", tmp_path / "missing.yaml")


def test_artifacts_json_round_trip(tmp_path):
    f = tmp_path / "x.bin"
    f.write_bytes(b"abc")
    ref = A.FileRef.of(f, tmp_path)
    assert ref.path == "x.bin" and ref.bytes == 3
    arts = [
        A.SurveyArtifact(
            run_dir=str(tmp_path),
            image_dir="/x",
            images=[A.ImageRecord(name="a.jpg", sha256="0" * 64, width=4, height=3, bytes=10)],
            skipped=[A.SkippedFile(name="b.jpg", reason="corrupt")],
            gps=[A.GpsFix(t=1.0, latitude=50.0, longitude=4.0, altitude=30.0)],
        ),
        A.ReconstructionArtifact(run_dir=str(tmp_path), registered=3, total=4, points=100),
        A.DenseCloudArtifact(run_dir=str(tmp_path), method="torch_mvs", n_points=5),
        A.BuildingCloudArtifact(run_dir=str(tmp_path), n_points=4, cluster_sizes=[4, 1]),
        A.BimArtifact(run_dir=str(tmp_path), units="mm", alpha_cm_per_bim_unit=0.1, n_faces=12),
        A.AlignmentArtifact(
            run_dir=str(tmp_path),
            bim_to_sfm=[[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)],
            init_candidates=[A.InitCandidate(rotation_index=0, score=2.4)],
        ),
        A.PriorsArtifact(
            run_dir=str(tmp_path), segmenter="projected_cloud", mask_dirs={"M0": "priors/masks/M0"}
        ),
        A.MetricsArtifact(run_dir=str(tmp_path), stages={"init": A.StageMetrics(rmse_px={"mean": 3.0})}),
        A.ReportArtifact(run_dir=str(tmp_path), overlays=["overlays/a.jpg"]),
    ]
    for a in arts:
        a.files["x"] = ref
        b = type(a).model_validate_json(a.model_dump_json())
        assert b == a
        assert b.content_hash() == a.content_hash()
        assert b.path("x") == f


def test_content_hash_ignores_run_location_but_not_content(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    for d in ("a", "b"):
        (tmp_path / d / "f").write_bytes(b"same")
    a = A.DenseCloudArtifact(run_dir=str(tmp_path / "a"), n_points=1)
    a.add_file("f", tmp_path / "a" / "f")
    b = A.DenseCloudArtifact(run_dir=str(tmp_path / "b"), n_points=1)
    b.add_file("f", tmp_path / "b" / "f")
    assert a.content_hash() == b.content_hash()
    (tmp_path / "b" / "f").write_bytes(b"different")
    b.add_file("f", tmp_path / "b" / "f")
    assert a.content_hash() != b.content_hash()
