"""The benchmark and tool scripts (``benchmarks/*.py``, ``scripts/*.py``, not packages) imported as modules by the tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def load_script(path: Path, name: str) -> ModuleType:
    """The script at ``path`` as module ``name``; registered in ``sys.modules`` while it runs its top level,
    because a dataclass in a script resolves its annotations through ``sys.modules``."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None, path
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
    finally:
        sys.modules.pop(spec.name, None)
    return module


def load_benchmark(name: str) -> ModuleType:
    """``benchmarks/<name>.py`` as module ``bench_<name>`` (``load_script``)."""
    return load_script(BENCHMARKS / f"{name}.py", f"bench_{name}")
