"""benchmarks/scale.py's measuring: peak memory of the process tree per finished task, growth exponents."""

from __future__ import annotations

import sys
from pathlib import Path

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


def test_stage_table_prints_ratio_and_growth_exponent() -> None:
    res = [
        {
            "label": f"N={n}",
            "n": n,
            "wall_s": 10.0 * n,
            "peak_rss_gb": 1.0,
            "stages": {"sfm": {"wall_s": t, "peak_rss_gb": 1.5}},
        }
        for n, t in ((24, 5.0), (100, 20.0), (200, 80.0))
    ]
    table = scale.stage_table(res)
    sfm = next(line for line in table.splitlines() if line.startswith("sfm"))
    assert sfm.split()[-2:] == ["16.00", "2.00"]  # 80/5; log(80/20)/log(2) = 2: quadratic
    total = next(line for line in table.splitlines() if line.startswith("total"))
    assert total.split()[-1] == "1.00"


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
