"""The library's layers (docs/ARCHITECTURE.md): the input and reconstruction layers import nothing above them."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

LIB = Path(__file__).resolve().parents[1] / "bim_align"
ABOVE = ("bim_align.align", "bim_align.priors", "bim_align.evaluate", "bim_align.progress", "bim_align.sites")


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):  # lazy imports inside functions count too
        if isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
        elif isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
    return names


@pytest.mark.parametrize("layer", ["io", "reconstruct"])
def test_lower_layers_do_not_import_the_ones_above(layer: str) -> None:
    bad = {
        f"{p.relative_to(LIB)}: {m}"
        for p in (LIB / layer).rglob("*.py")
        for m in _imports(p)
        if m.startswith(ABOVE)
    }
    assert not bad, f"{layer}/ imports from a layer above it: {sorted(bad)}"


def test_the_bottom_helpers_import_only_errors() -> None:
    for name in ("geometry.py", "errors.py"):
        own = {m for m in _imports(LIB / name) if m.startswith("bim_align")}
        assert own <= {"bim_align.errors"}, (name, own)
