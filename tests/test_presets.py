"""docs/PRESETS.md is generated from the config (bim_align.preset_table) and must agree with it."""

from __future__ import annotations

import pytest

from bim_align import preset_table
from bim_align.align import config as align_cfg
from bim_align.config import PRESET_NAMES, preset
from bim_align.paper_method import PAPER_TERMS


def _row(md: str, path: str, section: str) -> list[str]:
    part = md.split(section)[1].split("\n## ")[0]
    for line in part.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[0] == f"`{path}`":
            return cells
    raise AssertionError(f"no row {path} under {section!r}")


def test_the_page_in_docs_is_the_generated_one():
    assert preset_table.DOC_PATH.read_text() == preset_table.presets_markdown(), (
        "docs/PRESETS.md is out of date: run python3 -m bim_align.preset_table --write"
    )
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


@pytest.mark.parametrize("term", PAPER_TERMS, ids=lambda t: t.path)
def test_the_paper_preset_is_the_papers_method(term):
    """Every term beyond the paper is at the paper's value in the paper preset (issue 18 item 9)."""
    section, field = term.path.split(".")
    assert getattr(getattr(preset("paper"), section), field) == term.paper
    assert term.effect and "{" not in term.effect, "every difference states its measured effect"


def test_the_terms_beyond_the_paper_are_on_in_our_presets():
    """A term listed as beyond the paper differs from the paper in quick or default (else it is no difference)."""
    for term in PAPER_TERMS:
        section, field = term.path.split(".")
        ours = {repr(getattr(getattr(preset(n), section), field)) for n in ("quick", "default")}
        assert ours != {repr(term.paper)}, term.path


def test_the_readme_comparison_block_is_generated(tmp_path, monkeypatch):
    text = preset_table.README_PATH.read_text()
    assert preset_table.readme_text(text) == text, (
        "README comparison out of date: python3 -m bim_align.preset_table --write"
    )
    stale = tmp_path / "README.md"
    stale.write_text(text.replace("`coarse.icp_polish`", "`coarse.icp_polishing`", 1))
    monkeypatch.setattr(preset_table, "README_PATH", stale)
    assert preset_table.main(["--check"]) == 1
