"""The M0 segmenter registry: the built-ins under their config names, a toy entry registered in the test is built
by name, and each entry's cache token covers exactly the fields, files and settings it declares."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from pydantic import BaseModel, Field
from test_priors_helpers import BUILDING, make_scene

from bim_align.errors import InputError
from bim_align.io.colmap import read_sparse_model
from bim_align.priors.config import PriorsConfig
from bim_align.priors.segmentation import (
    SEGMENTERS,
    ProjectedCloudSegmenter,
    SegmenterEntry,
    SegmenterInputs,
    build_segmenter,
    outline_from_building_cloud,
    register_segmenter,
    segmenter_cache_token,
    segmenter_entry,
)

BUILT_INS = ["onnx", "onnx_prompt", "projected_cloud", "surface", "synthetic_labels"]


class HalfOptions(BaseModel):
    side: str = Field("left", pattern="^(left|right)$")
    """Which half of the image is building."""


class HalfSegmenter:
    """Toy M0: one half of every image is building, the half ``priors.segmenter_options.half.side`` says."""

    def __init__(self, side: str):
        self.side = side
        self.name = f"half:{side}"

    def segment(self, image_rgb: np.ndarray, name: str) -> np.ndarray:
        m = np.zeros(image_rgb.shape[:2], bool)
        w = m.shape[1] // 2
        m[:, :w] = True
        return m if self.side == "left" else ~m


def _build_half(x: SegmenterInputs) -> HalfSegmenter:
    entry = SEGMENTERS["half"]
    return HalfSegmenter(entry.settings(x.cfg).side)


@pytest.fixture
def half():
    entry = register_segmenter(
        SegmenterEntry(
            "half",
            HalfSegmenter,
            _build_half,
            fields=("beta",),
            files=lambda x: {"building": x.building_ply},
            options=HalfOptions,
        )
    )
    yield entry
    del SEGMENTERS["half"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return make_scene(tmp_path_factory.mktemp("registry_scene"), n_views=3, width=80, height=60)


def test_the_built_ins_keep_their_config_names():
    for name in BUILT_INS:
        assert PriorsConfig(segmenter=name).segmenter == name and segmenter_entry(name).name == name
    assert set(BUILT_INS) <= set(SEGMENTERS)
    assert [n for n in BUILT_INS if outline_from_building_cloud(n)] == ["projected_cloud", "surface"]
    assert not outline_from_building_cloud("onnx_semantic:model.onnx")
    with pytest.raises(InputError, match="'nosuch' is not a segmenter.*surface"):
        segmenter_entry("nosuch")
    with pytest.raises(InputError, match="synthetic survey folder"):
        build_segmenter("synthetic_labels", SegmenterInputs(PriorsConfig()))
    with pytest.raises(InputError, match="needs the SfM model"):
        build_segmenter("surface", SegmenterInputs(PriorsConfig()))


def test_a_registered_toy_is_built_by_name_and_recognised_by_its_class(half, tmp_path):
    x = SegmenterInputs(PriorsConfig(), building_ply=tmp_path / "building.ply")
    seg = build_segmenter("half", x)
    assert isinstance(seg, HalfSegmenter) and seg.name == "half:left"
    m = seg.segment(np.zeros((4, 6, 3), np.uint8), "a.jpg")
    assert m[:, :3].all() and not m[:, 3:].any()
    assert segmenter_cache_token(seg, x) == half.cache_token(seg, x)
    with pytest.raises(ValueError, match="already exists"):
        register_segmenter(SegmenterEntry("surface", HalfSegmenter, _build_half))


def test_a_cache_token_covers_the_declared_fields_and_files_only(half, tmp_path):
    building = tmp_path / "building.ply"
    building.write_text("one")
    x = SegmenterInputs(PriorsConfig(), building_ply=building)
    seg = build_segmenter("half", x)
    token = segmenter_cache_token(seg, x)
    assert segmenter_cache_token(seg, SegmenterInputs(PriorsConfig(beta=0.5), building_ply=building)) != token
    assert (
        segmenter_cache_token(seg, SegmenterInputs(PriorsConfig(photo_tolerance=0.2), building_ply=building))
        == token
    )  # a field the toy does not read
    building.write_text("two")
    assert segmenter_cache_token(seg, x) != token  # a declared file's content

    # an object no entry built is keyed by its name alone
    class Foreign:
        name = "foreign"

    assert segmenter_cache_token(Foreign(), x) == segmenter_cache_token(
        Foreign(), SegmenterInputs(PriorsConfig(beta=0.1))
    )


def test_the_projected_cloud_entry_builds_the_segmenter_and_its_token_follows_its_inputs(scene):
    root: Path = scene.root
    sparse = read_sparse_model(root / "sfm")
    x = SegmenterInputs(
        PriorsConfig(segmenter="projected_cloud"),
        sparse,
        root / "dense" / "dense.ply",
        root / "dense" / "building.ply",
    )
    seg = build_segmenter("projected_cloud", x)
    assert isinstance(seg, ProjectedCloudSegmenter)
    name = min(scene.cameras)
    cam = scene.cameras[name]
    m = seg.segment(np.zeros((cam.height, cam.width, 3), np.uint8), name)
    truth = scene.labels[name] == BUILDING
    assert (m & truth).sum() / (m | truth).sum() > 0.6  # the building cloud's outline
    token = segmenter_cache_token(seg, x)
    closer = dataclasses.replace(x, cfg=x.cfg.model_copy(update={"projection_close_factor": 3.0}))
    assert segmenter_cache_token(seg, closer) != token
    other = dataclasses.replace(x, cfg=x.cfg.model_copy(update={"surface_cell_factor": 3.0}))
    assert segmenter_cache_token(seg, other) == token  # the surface M0's setting is not the projected cloud's


def test_the_config_names_a_registered_segmenter_and_the_m0_stage_uses_it(half, scene, tmp_path):
    from bim_align.artifacts import BuildingCloudArtifact, DenseCloudArtifact, ReconstructionArtifact
    from bim_align.config import resolve_config
    from bim_align.io.images import scan_survey
    from bim_align.priors.masks import read_mask
    from bim_align.priors.stage import run_m0_and_depth
    from bim_align.run_folder import RunFolder

    root = scene.root
    cfg_file = tmp_path / "config.yaml"
    cfg_file.write_text("priors:\n  segmenter: half\n  segmenter_options:\n    half:\n      side: right\n")
    cfg = resolve_config("quick", cfg_file).priors
    args = (
        scan_survey(root / "images", root),
        ReconstructionArtifact(run_dir=str(root)),
        DenseCloudArtifact(run_dir=str(root), depth_dir="dense/depth"),
        BuildingCloudArtifact(run_dir=str(root)),
    )
    pri = run_m0_and_depth(*args, cfg, RunFolder(root))
    assert pri.segmenter == "half:right" and pri.summary["computed"]["M0"] == len(scene.cameras)
    for n in scene.cameras:
        m = read_mask(root / "priors" / "masks" / "M0" / f"{Path(n).stem}.png")
        w = m.shape[1] // 2
        assert m[:, w:].all() and not m[:, :w].any()
    assert (
        run_m0_and_depth(*args, cfg, RunFolder(root)).summary["computed"]["M0"] == 0
    )  # its cache token holds
    left = cfg.model_copy(update={"segmenter_options": {"half": {"side": "left"}}})
    assert run_m0_and_depth(*args, left, RunFolder(root)).summary["computed"]["M0"] == len(scene.cameras)
    with pytest.raises(ValueError, match="'nosuch' is not a segmenter"):
        PriorsConfig(segmenter="nosuch")


def test_the_auto_m3_rule_is_the_one_each_segmenter_entry_declares():
    from bim_align.artifacts import PriorsArtifact
    from bim_align.priors.config import PriorsConfig
    from bim_align.priors.refined_stage import resolved_m3_source
    from bim_align.priors.segmentation import SEGMENTERS, auto_m3_source

    assert auto_m3_source("surface") == "evidence_M0"
    assert auto_m3_source("projected_cloud") == "photo_consistency"
    assert auto_m3_source("onnx") == "M0" and auto_m3_source("no such segmenter") == "M0"
    entry = register_segmenter(
        SegmenterEntry("declares_trusted", HalfSegmenter, _build_half, m3_source="trusted_M0")
    )
    try:
        pri = PriorsArtifact(run_dir=".", segmenter=entry.name)
        assert resolved_m3_source(PriorsConfig(), pri) == "trusted_M0"
        assert resolved_m3_source(PriorsConfig(m3_source="M0"), pri) == "M0"  # an explicit rule wins
    finally:
        del SEGMENTERS[entry.name]
