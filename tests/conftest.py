"""Shared test setup: --runslow, CUDA detection, the Prefect harness and tiny-IFC fixtures, shared data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from helpers.ifc import TinyIfc, write_tiny_ifc
from helpers.prefect_harness import prefect_harness  # noqa: F401 - a fixture, registered for every test module

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DATA = SHARED / "data"

os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("OMP_NUM_THREADS", "2")


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--runslow", action="store_true", default=False, help="run tests marked slow")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    skip_slow = pytest.mark.skip(reason="slow: run with --runslow")
    try:
        import torch

        has_cuda = torch.cuda.is_available()
    except Exception:  # noqa: BLE001 - a broken torch install only loses the CUDA tests  # pragma: no cover
        has_cuda = False
    skip_cuda = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--runslow"):
            item.add_marker(skip_slow)
        if "cuda" in item.keywords and not has_cuda:
            item.add_marker(skip_cuda)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not DATA.is_dir():
        pytest.skip(f"shared data folder {DATA} not present")
    return DATA


@pytest.fixture(scope="session")
def tiny_ifc(tmp_path_factory: pytest.TempPathFactory) -> TinyIfc:
    """Three walls and a slab on one storey, in millimetres (``helpers.ifc``); read-only for tests."""
    return write_tiny_ifc(tmp_path_factory.mktemp("tiny-ifc") / "tiny.ifc")
