"""SfM options the COLMAP way (fast): camera groups, focal priors, pose priors, matcher choice, pair lists."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from bim_align.artifacts import ImageRecord, SurveyArtifact
from bim_align.io.exif import GpsPosition, exif_bytes, insert_exif, read_exif
from bim_align.reconstruct.config import SfmConfig
from bim_align.reconstruct.pairs import bag_of_words, retrieval_pairs, sequence_pairs, write_pair_list
from bim_align.reconstruct.sfm import (
    _extract,
    _threads,
    _write_pose_priors,
    camera_groups,
    choose_matcher,
    extraction_plan,
)


def _textured(w: int, h: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = (rng.random((h // 8, w // 8, 3)) * 255).astype(np.uint8)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


def _write(folder: Path, name: str, w: int, h: int, seed: int, exif: bytes | None = None) -> None:
    data = cv2.imencode(".jpg", _textured(w, h, seed))[1].tobytes()
    (folder / name).write_bytes(insert_exif(data, exif) if exif else data)


@pytest.fixture
def two_cameras(tmp_path: Path):
    """3 photos of a 'DJI FC6310' at 400x300 with a 24 mm (35 mm-eq.) focal length, 3 at 320x240 with no EXIF."""
    img = tmp_path / "images"
    img.mkdir()
    recs = []
    for i in range(6):
        name, (w, h) = f"{i:02d}.jpg", ((400, 300) if i % 2 == 0 else (320, 240))
        ex = (
            exif_bytes(
                make="DJI", model="FC6310", focal_35mm=24, gps=GpsPosition(47.0 + i * 1e-4, 8.0, 400.0)
            )
            if i % 2 == 0
            else None
        )
        _write(img, name, w, h, i, ex)
        recs.append(ImageRecord(name=name, sha256="0" * 64, width=w, height=h, bytes=1))
    survey = SurveyArtifact(run_dir=str(tmp_path), image_dir=str(img), images=recs)
    return survey, {r.name: read_exif(img / r.name) for r in recs}


def test_groups_by_exif_camera_and_size(two_cameras):
    survey, exif = two_cameras
    groups = camera_groups(survey, exif)
    assert [(len(g.names), g.key) for g in groups] == [
        (3, "DJI FC6310-277.4px-400x300"),
        (3, "unknown-320x240"),
    ]
    assert groups[0].names == ["00.jpg", "02.jpg", "04.jpg"]
    assert groups[0].focal_px == pytest.approx(24 * 500 / math.hypot(36, 24))
    assert groups[1].focal_px is None
    # single_camera ignores EXIF, but never puts two sizes into one camera (COLMAP would drop them).
    single = camera_groups(survey, exif, single_camera=True)
    assert sorted(g.key for g in single) == ["unknown-320x240", "unknown-400x300"]


def test_extraction_keeps_both_cameras_with_their_focal_priors(two_cameras, tmp_path: Path):
    import pycolmap

    survey, exif = two_cameras
    groups = camera_groups(survey, exif)
    db = tmp_path / "database.db"
    cams = _extract(db, Path(survey.image_dir), groups, SfmConfig(max_num_features=500), gpu=False)
    assert [(c["images"], c["focal_source"]) for c in cams] == [(3, "exif (colmap)"), (3, "default")]
    assert cams[0]["focal_px"] == pytest.approx(groups[0].focal_px, rel=1e-3)
    assert cams[1]["focal_px"] == pytest.approx(1.2 * 320)  # COLMAP's guess where EXIF has nothing
    database = pycolmap.Database.open(str(db))
    try:
        by_cam: dict[int, list[str]] = {}
        for im in database.read_all_images():
            by_cam.setdefault(im.camera_id, []).append(im.name)
            assert database.num_keypoints_for_image(im.image_id) > 50
        assert sorted(map(sorted, by_cam.values())) == [
            ["00.jpg", "02.jpg", "04.jpg"],
            ["01.jpg", "03.jpg", "05.jpg"],
        ]
        assert database.num_pose_priors() == 3  # COLMAP's reader took the EXIF GPS itself
    finally:
        database.close()
    # MCAP-style positions for the photos without EXIF GPS are added; the EXIF ones are not doubled.
    gps = {f"{i:02d}.jpg": (47.0 + i * 1e-4, 8.0, 400.0) for i in range(6)}
    assert _write_pose_priors(db, gps, 3.0) == 3
    database = pycolmap.Database.open(str(db))
    try:
        priors = database.read_all_pose_priors()
        assert len(priors) == 6
        names = {im.image_id: im.name for im in database.read_all_images()}
        for p in priors:
            assert p.coordinate_system == pycolmap.PosePriorCoordinateSystem.WGS84
            assert np.allclose(p.position, gps[names[p.corr_data_id.id]], atol=1e-6)
    finally:
        database.close()


def test_focal_prior_from_our_exif_where_colmap_finds_none(tmp_path: Path):
    """A PNG with a focal length in our scan: COLMAP's reader has no EXIF there, ours stands in."""
    img = tmp_path / "images"
    img.mkdir()
    recs = []
    for i in range(3):
        cv2.imwrite(str(img / f"{i}.png"), _textured(320, 240, i))
        recs.append(
            ImageRecord(name=f"{i}.png", sha256="0" * 64, width=320, height=240, bytes=1, focal_px=300.0)
        )
    survey = SurveyArtifact(run_dir=str(tmp_path), image_dir=str(img), images=recs)
    groups = camera_groups(survey, {r.name: read_exif(img / r.name) for r in recs})
    cams = _extract(tmp_path / "db.db", img, groups, SfmConfig(max_num_features=300), gpu=False)
    assert cams == [
        {
            "camera_id": 1,
            "key": "unknown-300.0px-320x240",
            "images": 3,
            "focal_px": 300.0,
            "focal_source": "exif",
            "sift_first_octave": -1,
            "extraction_threads": _threads(SfmConfig()),
        }
    ]


def test_extraction_plan_bounds_sift_memory():
    cfg = SfmConfig(num_threads=16)
    assert extraction_plan((320, 240), cfg, gpu=False) == (-1, 16)  # small: upsampled, all threads
    # Herz-Jesu's 3072x2048: no upsampling (a 6144x4096 first octave is 1.8 GB per thread), 4 threads in 2 GB.
    assert extraction_plan((3072, 2048), cfg, gpu=False) == (0, 4)
    # 20 MP is worked at max_image_size 3200 (6.8 MP): the same bound.
    assert extraction_plan((5472, 3648), cfg, gpu=False) == (0, 4)
    assert (
        extraction_plan((5472, 3648), cfg.model_copy(update={"extraction_memory_gb": 0.1}), gpu=False)[1] == 1
    )
    assert extraction_plan((5472, 3648), cfg, gpu=True) == (0, 16)  # the GPU holds its own scale space
    assert extraction_plan((1600, 1200), cfg, gpu=False)[0] == -1


def test_matcher_choice_has_no_cliff():
    cfg = SfmConfig()
    assert choose_matcher(100, 0, cfg) == "exhaustive"
    assert choose_matcher(101, 0, cfg) == "sequential"
    assert choose_matcher(500, 400, cfg) == "spatial"
    assert choose_matcher(500, 100, cfg) == "sequential"  # GPS on too few photos to pair the rest
    assert choose_matcher(10, 10, SfmConfig(matcher="spatial")) == "spatial"


def test_sequence_pairs_grow_as_n_log_n():
    p = sequence_pairs(40, 3)
    assert (0, 1) in p and (0, 3) in p and (0, 4) in p and (0, 8) in p and (0, 32) in p
    assert (0, 5) not in p and (0, 39) not in p
    n100, n200 = len(sequence_pairs(100, 10)), len(sequence_pairs(200, 10))
    assert math.log2(n200 / n100) < 1.3  # the exponent between 100 and 200 photos


def test_retrieval_finds_the_loop_closure_the_sequence_misses(tmp_path: Path):
    """An orbit of 16 photos: the last ones see what the first ones saw (shared descriptors)."""
    rng = np.random.default_rng(0)
    places = [rng.normal(size=(60, 128)).astype(np.float32) for _ in range(12)]

    def photo(k: int) -> np.ndarray:  # photo k sees places k and k+1 (mod 12) plus noise features
        return np.concatenate(
            [places[k % 12], places[(k + 1) % 12], rng.normal(size=(40, 128)).astype(np.float32)]
        )

    desc = [photo(k) for k in range(14)]  # photos 12 and 13 are back over places 0-2
    vec = bag_of_words(desc, words=64, per_image=200, seed=0)
    pairs = retrieval_pairs(vec, k=1, min_gap=3)
    assert (0, 12) in pairs and (1, 13) in pairs
    assert all(j - i >= 3 for i, j in pairs)
    n = write_pair_list(
        tmp_path / "pairs.txt", [f"{i}.jpg" for i in range(14)], pairs | sequence_pairs(14, 2)
    )
    lines = (tmp_path / "pairs.txt").read_text().splitlines()
    assert len(lines) == n and "0.jpg 12.jpg" in lines and "0.jpg 1.jpg" in lines


def test_cuda_asked_without_a_cuda_pycolmap_is_an_input_error(monkeypatch: pytest.MonkeyPatch):
    import pycolmap

    from bim_align.errors import InputError
    from bim_align.reconstruct.sfm import _use_gpu

    monkeypatch.setattr(pycolmap, "has_cuda", False)
    with pytest.raises(InputError, match="sfm.device is 'cuda'"):
        _use_gpu(SfmConfig(device="cuda"))
    assert _use_gpu(SfmConfig()) is False
    monkeypatch.setattr(pycolmap, "has_cuda", True)
    assert _use_gpu(SfmConfig()) is True and _use_gpu(SfmConfig(device="cpu")) is False


def test_mapper_options_reach_colmap_and_a_misspelt_one_is_refused_before_any_work(tmp_path: Path):
    from bim_align.errors import InputError
    from bim_align.reconstruct.sfm import mapping_options, run_sfm
    from bim_align.run_folder import RunFolder

    fn, opts = mapping_options(
        SfmConfig(mapper="incremental", mapper_options={"ba_global_frames_ratio": 1.4}, random_seed=3)
    )
    assert fn.__name__ == "incremental_mapping" and opts.random_seed == 3
    assert opts.ba_global_frames_ratio == pytest.approx(1.4) and opts.ba_refine_principal_point
    fn, opts = mapping_options(SfmConfig(mapper="global"), {"random_seed": 5})
    assert fn.__name__ == "global_mapping" and opts.random_seed == 5
    img = tmp_path / "images"
    img.mkdir()
    for i in range(3):
        _write(img, f"{i}.jpg", 64, 48, i)
    survey = SurveyArtifact(
        run_dir=str(tmp_path / "run"),
        image_dir=str(img),
        images=[
            ImageRecord(name=f"{i}.jpg", sha256="0" * 64, width=64, height=48, bytes=1) for i in range(3)
        ],
    )
    with pytest.raises(InputError, match="ba_global_frame_ratio"):
        run_sfm(
            survey,
            SfmConfig(mapper="incremental", mapper_options={"ba_global_frame_ratio": 1.4}),
            RunFolder(tmp_path / "run"),
        )
    assert not (tmp_path / "run" / "work" / "sfm" / "database.db").exists()  # refused before extraction


def test_auto_maps_large_surveys_globally_and_falls_back_when_the_global_model_is_short(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    from pydantic import ValidationError

    from bim_align.reconstruct import sfm

    cfg = SfmConfig()
    assert sfm.resolve_mapper(cfg, cfg.global_mapper_min_images - 1) == "incremental"
    assert sfm.resolve_mapper(cfg, cfg.global_mapper_min_images) == "global"
    assert sfm.resolve_mapper(SfmConfig(mapper="incremental"), 10_000) == "incremental"
    with pytest.raises(ValidationError, match="set sfm.mapper"):
        SfmConfig(mapper_options={"ba_global_frames_ratio": 1.4})

    class Model:
        def __init__(self, n: int):
            self.n = n

        def num_reg_images(self) -> int:
            return self.n

    calls = []

    def fake(kind: str, n: int):
        def fn(db, image_dir, out, options):
            calls.append((kind, Path(out).name))
            return {0: Model(n)}

        return fn

    def options(cfg, overrides=None, mapper=None):
        return fake(mapper, {"global": 150, "incremental": 190}[mapper]), None

    monkeypatch.setattr(sfm, "mapping_options", options)
    recs, info = sfm._map(tmp_path / "db", tmp_path, tmp_path / "models", cfg, 200)
    assert [c[0] for c in calls] == ["global", "incremental"] and recs[0].n == 190
    assert info == {
        "mapper": "incremental",
        "fallback": {"global_registered": 150, "incremental_registered": 190},
    }
    calls.clear()
    recs, info = sfm._map(tmp_path / "db", tmp_path, tmp_path / "m2", SfmConfig(mapper="global"), 200)
    assert [c[0] for c in calls] == ["global"] and info == {"mapper": "global"}  # named: no fallback
