"""docs/PRESETS.md is generated from the config (bim_align.preset_table) and must agree with it."""

from __future__ import annotations

import pytest

from bim_align import preset_table
from bim_align.align import config as align_cfg
from bim_align.config import PRESET_NAMES, preset


def _row(md: str, path: str, section: str) -> list[str]:
    part = md.split(section)[1].split("\n## ")[0]
    for line in part.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == f"`{path}`":
            return cells
    raise AssertionError(f"no row {path} under {section!r}")


def test_the_page_in_docs_is_the_generated_one():
    assert preset_table.DOC_PATH.read_text() == preset_table.presets_markdown(), (
        "docs/PRESETS.md is out of date: run python3 -m bim_align.preset_table --write")
    assert preset_table.main(["--check"]) == 0


def test_a_changed_preset_changes_the_page_and_fails_the_check(monkeypatch, capsys):
    monkeypatch.setitem(align_cfg.PRESETS["paper"]["fine"], "iterations", 12_345)
    md = preset_table.presets_markdown()
    assert _row(md, "fine.iterations", "### fine")[1:4] == ["`250`", "`1500`", "`12_345`"]
    assert preset_table.main(["--check"]) == 1
    assert "out of date" in capsys.readouterr().err


def test_a_setting_equal_in_every_preset_is_not_listed_as_differing(monkeypatch):
    for name in PRESET_NAMES:
        monkeypatch.setitem(align_cfg.PRESETS[name]["fine"], "iterations", 777)
    md = preset_table.presets_markdown()
    with pytest.raises(AssertionError, match="no row"):
        _row(md, "fine.iterations", "### fine")


@pytest.mark.parametrize("path", [p for p, _ in preset_table.BEYOND_PAPER])
def test_beyond_the_paper_rows_show_each_presets_value(path):
    """Every listed setting exists (a renamed field fails here) and its row holds the preset's value."""
    md = preset_table.DOC_PATH.read_text()
    cells = _row(md, path, "## Beyond the paper")
    section, field = path.split(".")
    for name, cell in zip(PRESET_NAMES, cells[1:4], strict=True):
        value = getattr(getattr(preset(name), section), field)
        assert cell == preset_table._cell(value), (name, path)
