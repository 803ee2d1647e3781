"""End to end on a generated quick survey: load_bim -> init -> ICP -> evaluate_run (slow: renders photos)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from helpers.benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_synthetic_survey_init_icp_manual_oracle(tmp_path):
    bench = load_benchmark("initial")
    args = argparse.Namespace(
        work=str(tmp_path),
        preset="quick",
        reuse=False,
        pipeline=False,
        variant="plain",
        zoo=False,
        real_facade=False,
        up_axis=None,
        allow_validation=False,
    )
    row = bench.bench_seed(0, args)
    st = row["stages"]
    assert set(st) >= {"init", "icp", "manual", "oracle"}
    assert row["init_rot_err_deg"] < 15.0 and row["icp_rot_err_deg"] < 1.0
    assert st["oracle"]["px"]["mean"] < 0.01  # ground-truth cameras: the floor is exact
    assert st["manual"]["px"]["mean"] < 0.5  # 30 pairs with 2 cm noise
    assert st["icp"]["px"]["mean"] < st["init"]["px"]["mean"]
    assert st["init"]["unreg"] == 0
