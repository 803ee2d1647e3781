"""benchmarks/ifc_roundtrip.py --rescore: an earlier run is copied, never written in place."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
from helpers.benchmarks import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


def _bench():
    return load_benchmark("ifc_roundtrip")


def test_rescore_copies_the_run_and_takes_its_seed(tmp_path: Path) -> None:
    bench = _bench()
    src = tmp_path / "old" / "site"
    (src / "survey").mkdir(parents=True)
    (src / "survey" / "site.json").write_text(json.dumps({"seed": 7}))
    (src / "base").mkdir()
    (src / "base" / "marker").write_text("x")
    args = bench.build_parser().parse_args(
        [
            "--rescore",
            str(tmp_path / "old"),
            "--work",
            str(tmp_path / "new"),
            "--name",
            "site",
            "--set",
            "seed=3",
        ]
    )
    bench.prepare_rescore(args)
    assert args.seed == 7 and args.reuse
    assert (tmp_path / "new" / "site" / "base" / "marker").read_text() == "x"
    assert args.sets == ["seed=3"]


def test_rescore_needs_a_finished_run(tmp_path: Path) -> None:
    bench = _bench()
    args = argparse.Namespace(rescore=tmp_path / "nothing", work=tmp_path / "w", name="site")
    with pytest.raises(SystemExit, match="site.json"):
        bench.prepare_rescore(args)
