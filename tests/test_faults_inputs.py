"""Issue 15 rows 8, 9, 10 and 12 (inputs): every bad input is refused in seconds, before SfM, naming it.

NaN / empty / truncated / 1000x-off BIMs, IFC-ZIP bombs, a 30000x30000 PNG bomb (time and peak memory
measured in a subprocess), JPEGs with trailers (accepted), photos of another size or camera
(reported), config values out of bounds (one line each, exit 2, before Prefect is imported),
``evaluate --run typo`` (refused, nothing created).
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time
import zipfile
import zlib
from pathlib import Path

import annotated_types as at
import cv2
import numpy as np
import pytest
import trimesh
from helpers.ifc import write_tiny_ifc
from PIL import Image

from bim_align.config import PRESET_NAMES, ConfigError, PipelineConfig, preset, resolve_config
from bim_align.configbase import StageConfig
from bim_align.errors import InputError
from bim_align.io import bim as bim_io
from bim_align.io.bim import read_bim_files
from bim_align.io.ifc import read_ifc
from bim_align.io.images import check_image_bytes, jpeg_end, scan_survey, write_survey
from bim_align.io.mcap import McapConfig
from bim_align.preflight import likely_units, preflight

REPO = Path(__file__).resolve().parents[1]


# --- builders ----------------------------------------------------------------------------------


def _photo(path: Path, seed: int, w: int = 64, h: int = 48, camera: tuple[str, str] | None = None) -> None:
    rgb = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    if camera is None:
        cv2.imwrite(str(path), rgb[:, :, ::-1])
        return
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = camera
    Image.fromarray(rgb).save(path, exif=exif, quality=90)


def _photos(d: Path, n: int = 3, **kw) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        _photo(d / f"{i:04d}.jpg", i, **kw)
    return d


def _box_obj(path: Path, extents=(20.0, 10.0, 8.0)) -> Path:
    path.write_text(
        trimesh.exchange.obj.export_obj(trimesh.creation.box(extents=list(extents)), include_normals=False)
    )
    return path


def _metres() -> PipelineConfig:
    return resolve_config("quick", overrides={"bim": {"units": "m"}})


@pytest.fixture(scope="module")
def ifc_file(tmp_path_factory) -> Path:
    """Three 5 m x 3 m walls, 3 m apart, in millimetres (``helpers.ifc``)."""
    return write_tiny_ifc(tmp_path_factory.mktemp("ifc") / "walls.ifc", n_walls=3, slab=False).path


def _png_bomb(path: Path, side: int = 30000, rows_per_block: int = 1000) -> None:
    """A valid grey PNG of side x side zeros in about 1 MB, written without holding its pixels."""
    assert side % rows_per_block == 0
    raw = bytes((side + 1) * rows_per_block)  # filter byte + row, all zero
    c = zlib.compressobj(9)
    first = c.compress(raw) + c.flush(zlib.Z_FULL_FLUSH)  # byte-aligned, no back-reference before it
    header, block = first[:2], first[2:]
    tail = c.flush(zlib.Z_FINISH)[:-4]  # the final empty block, without its (one-block) checksum
    adler = 1
    for _ in range(side // rows_per_block):
        adler = zlib.adler32(raw, adler)
    idat = header + block * (side // rows_per_block) + tail + struct.pack(">I", adler)

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", idat)
        + chunk(b"IEND", b"")
    )


# --- row 8: the BIM is checked before SfM -------------------------------------------------------


def test_nan_bim_refused_before_sfm_in_seconds(tmp_path):
    bim = _box_obj(tmp_path / "nan.obj")
    bim.write_text(bim.read_text().replace("v 10.00000000", "v nan", 1))
    assert "v nan" in bim.read_text()
    images = _photos(tmp_path / "imgs")
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"nan\.obj.*not finite"):
        preflight([bim], preset("quick"), images=images)
    assert time.perf_counter() - t0 < 5.0
    with pytest.raises(InputError, match=r"nan\.obj.*not finite"):  # the load-bim stage's reader too
        read_bim_files([bim], PipelineConfig().bim)


def test_flow_validate_inputs_is_the_preflight(tmp_path):
    from flows.survey import validate_inputs

    bim = _box_obj(tmp_path / "nan.obj")
    bim.write_text(bim.read_text().replace("v 10.00000000", "v nan", 1))
    with pytest.raises(InputError, match="not finite"):
        validate_inputs([str(bim)], None, preset("quick"), images=str(_photos(tmp_path / "imgs")))
    good = _box_obj(tmp_path / "good.obj")
    mixed = _photos(tmp_path / "mixed")
    _photo(mixed / "big.jpg", 9, w=80, h=60)
    rep = validate_inputs([str(good)], None, _metres(), images=str(mixed))
    assert rep.images == 4 and any("big.jpg" in w for w in rep.warnings)


def test_empty_and_degenerate_bims_are_refused(tmp_path):
    cloud = tmp_path / "points.ply"
    cloud.write_text(
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n"
    )
    with pytest.raises(InputError, match=r"points\.ply.*no triangle faces"):
        preflight([cloud], preset("quick"))
    flat = tmp_path / "flat.obj"
    flat.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # collinear: zero area
    with pytest.raises(InputError, match=r"flat\.obj.*no surface area"):
        preflight([flat], preset("quick"))


def test_truncated_ifc_refused_and_whole_one_loads(tmp_path, ifc_file):
    whole = read_ifc(ifc_file)
    assert len(whole.element_ids) == 3 and whole.units == "mm"
    data = ifc_file.read_bytes()
    cut = tmp_path / "cut.ifc"
    cut.write_bytes(data[: int(len(data) * 0.75)])  # ifcopenshell alone loads this as 2 of 3 walls
    with pytest.raises(InputError, match=r"cut\.ifc.*truncated"):
        read_ifc(cut)
    with pytest.raises(InputError, match=r"cut\.ifc.*truncated"):
        preflight([cut], preset("quick"))
    zipped = tmp_path / "cut.ifczip"
    with zipfile.ZipFile(zipped, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("model.ifc", data[: int(len(data) * 0.75)])
    with pytest.raises(InputError, match=r"cut\.ifczip.*truncated"):
        read_ifc(zipped)
    rep = preflight([ifc_file], preset("quick"))
    assert rep.bim[0].units == "mm" and rep.bim[0].extent_m == pytest.approx(11.0, rel=0.02)


def test_ifc_zip_bomb_refused_before_extraction(tmp_path, ifc_file):
    text = ifc_file.read_bytes()
    bomb = tmp_path / "bomb.ifczip"
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:  # 20 MB of blanks: 1000x compression
        z.writestr("model.ifc", text.replace(b"ENDSEC;", b" " * 20_000_000 + b"ENDSEC;", 1))
    assert bomb.stat().st_size < 100_000
    t0 = time.perf_counter()
    with pytest.raises(InputError, match=r"bomb\.ifczip.*would unpack to 20 MB.*max_zip_ratio"):
        read_ifc(bomb)
    assert time.perf_counter() - t0 < 1.0  # nothing was inflated
    # The size cap, configurable: an honest 2 MB IFC (ratio about 2) over a 1 MB limit.
    big = tmp_path / "big.ifczip"
    with zipfile.ZipFile(big, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr(
            "model.ifc",
            text.replace(b"ENDSEC;", b"/*" + os.urandom(1_000_000).hex().encode() + b"*/ENDSEC;", 1),
        )
    cfg = resolve_config("quick", overrides={"inputs": {"max_zip_uncompressed_mb": 1.0}})
    with pytest.raises(InputError, match=r"big\.ifczip.*the limits are 1 MB"):
        preflight([big], cfg)
    assert len(read_ifc(big).element_ids) == 3  # within the default 2 GB it is a good model


def test_bim_1000x_off_in_units_is_refused_with_the_likely_unit(tmp_path):
    bim = _box_obj(tmp_path / "site.obj", extents=(20000.0, 10000.0, 8000.0))  # a 20 m block in mm
    as_metres = resolve_config("quick", overrides={"bim": {"units": "m"}})
    with pytest.raises(InputError, match=r"site\.obj.*20000 m.*looks like mm.*bim\.units: mm"):
        preflight([bim], as_metres)
    rep = preflight([bim], resolve_config("quick", overrides={"bim": {"units": "mm"}}))
    assert rep.bim[0].extent_m == pytest.approx(20.0)
    assert likely_units(20.0, 1.0, 2000.0, exclude="mm") == "m"
    unknown = preflight([bim], preset("quick"))  # no units anywhere: not checkable, said so
    assert unknown.bim[0].extent_m is None and any("units are unknown" in w for w in unknown.warnings)


def test_preflight_parse_is_reused_by_the_load_bim_stage(tmp_path, monkeypatch):
    bim = _box_obj(tmp_path / "b.obj")
    cfg = resolve_config("quick", overrides={"bim": {"units": "m"}})
    calls = []
    real = bim_io.read_bim_file
    monkeypatch.setattr(bim_io, "read_bim_file", lambda *a, **k: calls.append(a[0]) or real(*a, **k))
    preflight([bim], cfg)
    assert len(calls) == 1
    first = read_bim_files([bim.resolve()], cfg.bim)  # the load-bim stage: served from the preflight
    assert len(calls) == 1 and first.sources == [str(bim.resolve())]
    read_bim_files([bim], cfg.bim)  # the stage emptied the cache: parsed again
    assert len(calls) == 2
    preflight([bim], cfg)
    _box_obj(bim, extents=(30.0, 10.0, 8.0))  # changed content: never served stale
    assert np.ptp(read_bim_files([bim], cfg.bim).vertices[:, 0]) == pytest.approx(30.0)


# --- row 9: the pixel bomb ---------------------------------------------------------------------


def test_pixel_bomb_refused_in_seconds_with_little_memory(tmp_path):
    d = _photos(tmp_path / "survey")
    _png_bomb(d / "bomb.png")
    assert (d / "bomb.png").stat().st_size < 3_000_000
    with pytest.raises(Image.DecompressionBombError):  # PIL refuses too, but only above its own fixed limit
        Image.open(d / "bomb.png")
    bim = _box_obj(tmp_path / "b.obj")
    script = f"""
import json, resource, sys, time
from bim_align.errors import InputError
from bim_align.io.images import scan_survey
from bim_align.preflight import preflight
from bim_align.config import preset
out = {{}}
for name, fn in (("scan", lambda: scan_survey({str(d)!r}, {str(tmp_path / "run")!r})),
                 ("preflight", lambda: preflight([{str(bim)!r}], preset("quick"), images={str(d)!r}))):
    t0 = time.perf_counter()
    try:
        fn()
        out[name] = None
    except InputError as e:
        out[name] = [str(e), time.perf_counter() - t0]
# VmHWM: this process's own peak (ru_maxrss would include the forking pytest's memory)
hwm = [l for l in open("/proc/self/status") if l.startswith("VmHWM")]
out["peak_mb"] = int(hwm[0].split()[1]) / 1024 if hwm else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""
    res = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, cwd=REPO, check=False
    )
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout.strip().splitlines()[-1])
    for name in ("scan", "preflight"):
        msg, wall = out[name]
        assert "bomb.png" in msg and "30000x30000" in msg and "max_image_megapixels" in msg
        assert wall < 5.0, out
    assert out["peak_mb"] < 500, out  # measured 147 MB, interpreter and imports included


def test_pixel_limit_is_configurable(tmp_path):
    d = _photos(tmp_path / "survey", w=640, h=480)
    cfg = resolve_config("quick", overrides={"inputs": {"max_image_megapixels": 0.2}})
    bim = _box_obj(tmp_path / "b.obj")
    with pytest.raises(InputError, match=r"0000\.jpg: 640x480.*0\.2 MP"):
        preflight([bim], cfg, images=d)
    assert preflight([bim], _metres(), images=d).images == 3


# --- row 12: JPEG trailers, mixed sizes -----------------------------------------------------------


def test_jpeg_with_trailer_accepted_truncated_refused(tmp_path):
    _, buf = cv2.imencode(".jpg", np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8))
    good = buf.tobytes()
    with_trailer = good + b"\x00\x00MOTION-PHOTO-TRAILER" + good  # phones append a second stream
    assert jpeg_end(with_trailer) == len(good)
    img, reason = check_image_bytes("a.jpg", with_trailer)
    assert reason is None and img.shape == (48, 64, 3)
    # A truncated JPEG whose EXIF-like segment holds a whole thumbnail (and so an end marker).
    thumb = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
    app = b"\xff\xe1" + struct.pack(">H", len(thumb) + 2) + thumb
    framed = good[:2] + app + good[2:]
    assert check_image_bytes("b.jpg", framed)[1] is None
    cut = framed[: len(app) + len(good) // 2]
    assert b"\xff\xd9" in cut and check_image_bytes("c.jpg", cut)[1].startswith("truncated JPEG")
    d = _photos(tmp_path / "survey")
    (d / "trailer.jpg").write_bytes(with_trailer)
    assert "trailer.jpg" in [r.name for r in scan_survey(d, tmp_path / "run").images]


def test_photos_of_another_size_or_camera_are_reported_not_dropped(tmp_path):
    d = _photos(tmp_path / "survey", n=4, camera=("DJI", "FC6310"))
    _photo(d / "0100.jpg", 7, w=80, h=60, camera=("DJI", "FC6310"))
    _photo(d / "0101.jpg", 8, camera=("Sony", "ILCE-7RM4"))
    art = scan_survey(d, tmp_path / "run")
    assert len(art.images) == 6  # nobody is dropped
    write_survey(art, tmp_path / "run" / "survey.json")
    summary = json.loads((tmp_path / "run" / "survey.json").read_text())["summary"]
    groups = summary["size_groups"]
    assert groups[0] == {"width": 64, "height": 48, "camera": "DJI FC6310", "count": 4}
    assert {(g["width"], g["height"], g["camera"], tuple(g["images"])) for g in groups[1:]} == {
        (80, 60, "DJI FC6310", ("0100.jpg",)),
        (64, 48, "Sony ILCE-7RM4", ("0101.jpg",)),
    }
    size_w = [w for w in summary["warnings"] if "80x60" in w]
    assert size_w and "0100.jpg" in size_w[0] and "single_camera" in size_w[0]
    assert any("2 cameras" in w for w in summary["warnings"])
    pre = preflight([_box_obj(tmp_path / "b.obj")], _metres(), images=d)  # the same groups, from headers
    assert pre.size_groups == groups and pre.warnings == summary["warnings"]


# --- row 10: config bounds -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "over,path",
    [
        ({"fine": {"iterations": -5}}, "fine.iterations"),
        ({"dense": {"num_depth_planes": 0}}, "dense.num_depth_planes"),
        ({"sfm": {"min_registered_fraction": -1}}, "sfm.min_registered_fraction"),
        ({"priors": {"depth_std": [0.2, 0.0, 0.2]}}, "priors.depth_std[1]"),
        ({"inputs": {"max_image_megapixels": 0}}, "inputs.max_image_megapixels"),
    ],
)
def test_config_values_out_of_bounds_are_refused(over, path):
    with pytest.raises(ConfigError) as e:
        resolve_config("quick", overrides=over)
    assert len(e.value.lines) == 1 and e.value.lines[0].startswith(f"{path}: ")
    with pytest.raises(ValueError):
        McapConfig(max_images=0)


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_every_preset_validates(name):
    p = preset(name)
    assert PipelineConfig.model_validate(p.model_dump()) == p


_UNBOUNDED = {("VerifyConfig", "min_score")}  # a threshold on a score that may be negative: any real is valid
_BOUND = (at.Gt, at.Ge, at.Lt, at.Le, at.Interval)


def _configs(model, seen):
    if model in seen:
        return
    seen.add(model)
    yield model
    for f in model.model_fields.values():
        for t in (f.annotation, *getattr(f.annotation, "__args__", ())):
            if isinstance(t, type) and issubclass(t, StageConfig):
                yield from _configs(t, seen)


def test_every_numeric_config_field_has_a_bound():
    missing = []
    for model in [*_configs(PipelineConfig, set()), McapConfig]:
        for name, f in model.model_fields.items():
            ann = f.annotation
            args = [a for a in getattr(ann, "__args__", (ann,)) if a is not type(None)]
            if (model.__name__, name) in _UNBOUNDED:
                continue
            if (
                args
                and all(a in (int, float) for a in args)
                and not any(isinstance(m, _BOUND) for m in f.metadata)
            ):
                missing.append(f"{model.__name__}.{name}")
            elif getattr(ann, "__origin__", None) is list and ann.__args__[0] in (int, float):
                missing.append(f"{model.__name__}.{name} (its items: list[PositiveFloat] etc.)")
    assert not missing, f"numeric config fields without bounds: {missing}"


# --- CLI: one line each, before Prefect; exit codes; evaluate typo ----------------------------------


def _cli(args: list[str], cwd: Path) -> tuple[int, list[str], bool, float]:
    """Run ``bim-align`` in a fresh interpreter: (rc, stderr lines, whether Prefect got imported, seconds)."""
    script = (
        "import sys, time; t0 = time.perf_counter(); from bim_align.cli import main; rc = main(sys.argv[1:]); "
        "print('RESULT', rc, 'prefect' in sys.modules, time.perf_counter() - t0)"
    )
    res = subprocess.run(
        [sys.executable, "-c", script, *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        check=False,
    )
    last = [line for line in res.stdout.splitlines() if line.startswith("RESULT")][-1].split()
    return int(last[1]), [x for x in res.stderr.splitlines() if x.strip()], last[2] == "True", float(last[3])


def test_cli_config_errors_are_one_line_each_before_prefect(tmp_path):
    images = _photos(tmp_path / "imgs")
    bim = _box_obj(tmp_path / "b.obj")
    cfg = tmp_path / "bad.yaml"
    cfg.write_text(
        "fine:\n  iterations: -5\ndense:\n  num_depth_planes: 0\nsfm:\n  min_registered_fraction: -1\n"
    )
    out = tmp_path / "out"
    rc, err, prefect, wall = _cli(
        ["run", "--images", str(images), "--bim", str(bim), "--out", str(out), "--config", str(cfg)], tmp_path
    )
    assert rc == 2 and not prefect and not out.exists()
    assert len(err) == 3 and all(e.startswith("bim-align run: error: ") for e in err)
    assert {e.split(": ")[2] for e in err} == {
        "fine.iterations",
        "dense.num_depth_planes",
        "sfm.min_registered_fraction",
    }
    assert wall < 15.0


def test_cli_refuses_a_bad_bim_in_one_line_before_prefect(tmp_path):
    images = _photos(tmp_path / "imgs")
    bim = _box_obj(tmp_path / "nan.obj")
    bim.write_text(bim.read_text().replace("v 10.00000000", "v nan", 1))
    out = tmp_path / "out"
    rc, err, prefect, _ = _cli(
        ["run", "--images", str(images), "--bim", str(bim), "--out", str(out)], tmp_path
    )
    assert rc == 1 and not prefect and not out.exists()
    assert len(err) == 1 and err[0].startswith("bim-align run: error: ") and "nan.obj" in err[0]
    rc, err, _, _ = _cli(
        ["run", "--bim", str(bim), "--out", str(out)], tmp_path
    )  # neither --images nor --mcap
    assert rc == 2 and len(err) == 1 and "exactly one of --images" in err[0]


def test_cli_refuses_a_foreign_out_folder_before_prefect(tmp_path):
    out = tmp_path / "thesis"
    out.mkdir()
    (out / "thesis.docx").write_bytes(b"years of work")
    rc, err, prefect, _ = _cli(
        [
            "run",
            "--images",
            str(_photos(tmp_path / "imgs")),
            "--bim",
            str(_box_obj(tmp_path / "b.obj")),
            "--out",
            str(out),
        ],
        tmp_path,
    )
    assert rc == 2 and not prefect and len(err) == 1 and "thesis.docx" in err[0]
    assert [p.name for p in out.iterdir()] == ["thesis.docx"]


def test_evaluate_typo_creates_nothing(tmp_path, capsys):
    from bim_align.cli import main

    corr = tmp_path / "c.json"
    corr.write_text(json.dumps({"alpha_cm_per_bim_unit": 1.0, "correspondences": []}))
    assert main(["evaluate", "--run", str(tmp_path / "typo"), "--correspondences", str(corr)]) == 2
    assert not (tmp_path / "typo").exists()
    (tmp_path / "notes").mkdir()
    assert main(["evaluate", "--run", str(tmp_path / "notes"), "--correspondences", str(corr)]) == 2
    assert list((tmp_path / "notes").iterdir()) == []
    err = [x for x in capsys.readouterr().err.splitlines() if x]
    assert len(err) == 2 and "does not exist" in err[0] and "no run.json" in err[1]


@pytest.mark.parametrize(
    "status,code", [("ok", 0), ("needs_review", 3), ("failed", 1), ("running", 1), (None, 0)]
)
def test_run_exit_code_follows_the_recorded_status(tmp_path, status, code):
    from bim_align.cli import _exit_code

    (tmp_path / "run.json").write_text(json.dumps({"stages": {}} | ({"status": status} if status else {})))
    assert _exit_code(tmp_path, finished=True) == code


def test_run_help_documents_the_exit_codes(capsys):
    from bim_align.cli import main

    with pytest.raises(SystemExit) as e:
        main(["run", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for line in (
        "0    the run finished",
        "3    the run finished but needs review",
        "1    the run failed",
        "2    usage or config error",
    ):
        assert line in text


def test_correspondences_checked_by_the_preflight(tmp_path):
    bad = tmp_path / "c.json"
    bad.write_text(json.dumps({"correspondences": [{"image": "a.jpg", "pixel": [1.0], "bim": [0, 0, 0]}]}))
    with pytest.raises(InputError, match=r"c\.json.*correspondences\[0\]\.pixel") as e:
        preflight([], preset("quick"), correspondences=bad)  # checked first: before the BIM is even looked at
    assert "\n" not in str(e.value)
    bad.write_text("{not json")
    with pytest.raises(InputError, match=r"c\.json"):
        preflight([], preset("quick"), correspondences=bad)
