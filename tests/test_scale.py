"""benchmarks/scale.py's measuring: peak memory of the process tree per finished task, growth exponents."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import scale

CHILD = """
import time, numpy as np
a = np.ones(300_000_000 // 8)  # 300 MB, touched
time.sleep(0.6)  # held for a few samples, as a stage holds its memory
print("12:00:00 | INFO | Task run 'big-stage-a1f' - Finished in state Completed()", flush=True)
del a
time.sleep(0.6)
print("12:00:01 | INFO | Task run 'small-stage-0b2' - Finished in state Completed()", flush=True)
"""


def test_run_measured_charges_the_peak_to_the_task_that_finishes_next(tmp_path: Path) -> None:
    m = scale.run_measured([sys.executable, "-c", CHILD], tmp_path / "log.txt", {})
    assert m["rc"] == 0
    tasks = {t["task"]: t for t in m["tasks"]}
    assert list(tasks) == ["big-stage", "small-stage"]
    assert tasks["big-stage"]["peak_rss"] > 300e6
    assert tasks["small-stage"]["peak_rss"] < tasks["big-stage"]["peak_rss"] - 200e6
    assert m["peak_rss"] >= tasks["big-stage"]["peak_rss"]
    assert "Finished in state" in (tmp_path / "log.txt").read_text()


def test_run_measured_reads_the_consoles_stage_lines(tmp_path: Path) -> None:
    child = CHILD.replace(
        "12:00:00 | INFO | Task run 'big-stage-a1f' - Finished in state Completed()",
        "[ 1/2] sfm: ok in 1.2 s",
    ).replace(
        "12:00:01 | INFO | Task run 'small-stage-0b2' - Finished in state Completed()",
        "[ 2/2] dense: ok in 0.6 s",
    )
    m = scale.run_measured(
        [sys.executable, "-c", child + "print('      fine: step 5/10')"], tmp_path / "l", {}
    )
    tasks = {t["task"]: t for t in m["tasks"]}
    assert list(tasks) == ["sfm", "dense"] and tasks["sfm"]["state"] == "ok"
    assert tasks["sfm"]["peak_rss"] > 300e6 and tasks["dense"]["peak_rss"] < tasks["sfm"]["peak_rss"] - 200e6


def _result(n: int, stages: dict) -> dict:
    """One size's record as ``measure`` writes it (wall time 10 s per photo, peak 1 GB)."""
    return {"label": f"N={n}", "n": n, "wall_s": 10.0 * n, "peak_rss_gb": 1.0, "stages": stages}


def test_stage_table_prints_ratio_and_growth_exponent() -> None:
    res = [
        _result(n, {"sfm": {"wall_s": t, "peak_rss_gb": 1.5}})
        for n, t in ((24, 5.0), (100, 20.0), (200, 80.0))
    ]
    table = scale.stage_table(res)
    sfm = next(line for line in table.splitlines() if line.startswith("sfm"))
    assert sfm.split()[-2:] == ["16.00", "2.00"]  # 80/5; log(80/20)/log(2) = 2: quadratic
    total = next(line for line in table.splitlines() if line.startswith("total"))
    assert total.split()[-1] == "1.00"


def test_stage_table_shows_sfm_steps_and_marks_stages_served_from_the_cache() -> None:
    res = [
        _result(
            n,
            {
                "sfm": {
                    "wall_s": 3 * m,
                    "cached": True,
                    "peak_rss_gb": None,
                    "steps": scale.stage_steps({"extract_s": m, "match_s": m, "map_s": m, "pairs": 9}),
                },
                "dense": {"wall_s": 2.0 * n, "peak_rss_gb": 1.0, "steps": {}},
            },
        )
        for n, m in ((100, 10.0), (200, 40.0))
    ]
    lines = scale.stage_table(res).splitlines()
    assert any(line.startswith("sfm (cached)") for line in lines)
    mapping = next(line for line in lines if line.strip().startswith("map "))
    assert mapping.split()[-1] == "2.00"  # 10 s -> 40 s for twice the photos: quadratic
    assert not any(line.strip().startswith("pairs") for line in lines)  # only the *_s steps
    dense = next(line for line in lines if line.startswith("dense"))
    assert "cached" not in dense and dense.split()[-1] == "1.00"
    stages = {"survey": {"status": "ok"}, "sfm": {"status": "ok"}, "dense": {"status": "ok"}}
    assert scale.recomputed_before(stages, "dense") == ["sfm"]  # a changed config missed the cache
    stages["sfm"]["status"] = "cached"  # the photos' scan runs every time
    assert scale.recomputed_before(stages, "dense") == [] and scale.recomputed_before(stages, "nope") == []


def test_stage_peaks_from_the_run_log_when_the_console_is_silent(tmp_path: Path) -> None:
    from datetime import datetime

    t0 = datetime(2026, 1, 2, 3, 4, 5).timestamp()
    log = tmp_path / "log.txt"
    log.write_text(
        "2026-01-02 03:04:05,000 INFO    prefect.flow_runs: Beginning flow run 'x'\n"
        "I20260102 03:04:06 colmap noise\n"
        "2026-01-02 03:04:15,000 INFO    prefect.task_runs: Finished in state Completed()\n"
        "2026-01-02 03:04:25,000 INFO    prefect.task_runs: Finished in state Completed()\n"
    )
    timeline = [(t0 + k, (3 if 5 <= k <= 8 else 1) * 10**9) for k in range(25)]
    peaks = scale.stage_peaks_from_run_log(log, ["sfm", "dense"], timeline)
    assert peaks == {"sfm": 3 * 10**9, "dense": 10**9}
    assert scale.stage_peaks_from_run_log(log, ["sfm", "dense", "coarse"], timeline) is None  # counts differ


def _survey(tmp_path: Path, w: int, h: int) -> Path:
    """A survey folder with two cameras at w x h and correspondences made by projecting BIM points."""
    from bim_align.cameras import Camera
    from bim_align.geometry import look_at

    K = np.array([[0.9 * w, 0, w / 2], [0, 0.9 * w, h / 2], [0, 0, 1.0]])
    cams = [Camera(f"{i:04d}.jpg", K, look_at([8.0, 3.0 * i, 2.0], [0, 0, 1]), w, h) for i in range(2)]
    X = np.array([[0.5, -0.3, 1.2], [-0.4, 0.6, 0.4], [0.1, 0.1, 2.0]])
    corr = [
        {"image": c.name, "pixel": uv.tolist(), "bim": (1000 * x).tolist()}  # BIM in mm
        for c in cams
        for uv, x in zip(c.project(X)[0], X)
    ]
    sdir = tmp_path / "survey"
    sdir.mkdir()
    (sdir / "cameras.json").write_text(json.dumps({"cameras": [c.to_json() for c in cams]}))
    (sdir / "correspondences.json").write_text(
        json.dumps({"alpha_cm_per_bim_unit": 0.1, "correspondences": corr, "pairs": []})
    )
    return sdir


def test_scale_correspondences_puts_the_pixels_on_the_photos_grid(tmp_path: Path) -> None:
    from bim_align.io.correspondences import load_cameras_json, load_correspondences

    sdir = _survey(tmp_path, 400, 300)
    out = scale.scale_correspondences(sdir, tmp_path / "big", 4000, 3000)
    corr = load_correspondences(out)
    big = load_cameras_json(corr.cameras_path())  # the pairs' frame: the scaled cameras beside the file
    assert {c.width for c in big.values()} == {4000} and {c.height for c in big.values()} == {3000}
    for c in corr.correspondences:
        uv, _ = big[c.image].project(np.asarray(c.bim)[None] / 1000.0)
        assert np.abs(uv[0] - c.pixel).max() < 1e-6  # the truth projects onto the scaled pixel
    orig = json.loads((sdir / "correspondences.json").read_text())["correspondences"]
    assert corr.correspondences[0].pixel == pytest.approx([10 * v for v in orig[0]["pixel"]])
    with pytest.raises(ValueError, match="cannot scale"):
        scale.scale_correspondences(sdir, tmp_path / "odd", 4000, 2000)  # another aspect ratio


def test_accuracy_is_read_from_the_runs_metrics(tmp_path: Path) -> None:
    (tmp_path / "metrics.json").write_text(
        json.dumps(
            {
                "stages": {
                    "fine": {"rmse_px": {"mean": 1.5}, "rmse_cm": {"mean": 2.5}, "n_ray_misses": 0},
                    "init": {"rmse_px": {"mean": 9.0}, "rmse_cm": {}, "n_ray_misses": 4},
                }
            }
        )
    )
    acc = scale.run_accuracy(tmp_path)
    assert acc["fine"] == {"px": 1.5, "cm": 2.5, "ray_misses": 0} and acc["init"]["cm"] is None
    line = scale.accuracy_table([{"label": "N=24", "accuracy": acc}])
    assert line == "N=24: fine 1.50 px / 2.5 cm; init 9.00 px / - cm"
    assert scale.run_accuracy(tmp_path / "none") == {}


def test_full_photos_report_states_both_bars() -> None:
    import full_photos

    res = {
        "label": "Herz-Jesu full",
        "wall_s": 100.0,
        "peak_rss_gb": 3.4,
        "stages": {"sfm": {"wall_s": 60.0, "peak_rss_gb": 3.4}},
        "accuracy": {},
    }
    text = full_photos.report(res, {"0000.jpg": 0.004, "0001.jpg": 0.031})
    assert "peak RSS 3.40 GB (target <= 3 GB: NOT met)" in text
    assert "max 31.0 mm, mean 17.5 mm (target <= 2 cm: NOT met)" in text
    res["peak_rss_gb"] = 2.9
    text = full_photos.report(res, {"0000.jpg": 0.004})
    assert "target <= 3 GB: met" in text and "max 4.0 mm" in text and "target <= 2 cm: met" in text
    assert "no model to compare" in full_photos.report(res, {})


def test_sizes_run_apart_merge_into_one_table_with_their_growth_exponents(tmp_path, capsys):
    def result(n: int, sfm_s: float, dense_s: float) -> dict:
        return {
            "label": f"N={n} 4000x3000",
            "n": n,
            "rc": 0,
            "wall_s": sfm_s + dense_s,
            "peak_rss_gb": 1.0 + n / 100,
            "stages": {
                "sfm": {"wall_s": sfm_s, "peak_rss_gb": 0.5},
                "dense": {"wall_s": dense_s, "peak_rss_gb": 0.9},
            },
            "accuracy": {},
        }

    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps([result(200, 400.0, 800.0)]))  # the larger size first: merged by N
    b.write_text(json.dumps([result(100, 200.0, 200.0)]))
    assert scale.main(["--merge", str(a), str(b)]) == 0
    rows = {
        line.split()[0]: line.split() for line in capsys.readouterr().out.splitlines() if line[:1].isalpha()
    }
    assert rows["sfm"][-1] == "1.00" and rows["dense"][-1] == "2.00"  # exponents: t doubles / quadruples
    assert rows["total"][-1] == f"{np.log(1200 / 400) / np.log(2):.2f}"
