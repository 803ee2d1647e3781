"""The Prefect UI gets the run's overlays: the contact sheet as image markdown, a link per stage's overlays."""

from __future__ import annotations

from pathlib import Path

from flows import history


def _run_with_overlays(root: Path) -> Path:
    for stage in ("coarse", "fine", "initial"):
        (root / "overlays" / stage).mkdir(parents=True)
        (root / "overlays" / stage / "img_000.jpg").write_bytes(b"\xff\xd8jpg")
    (root / "overlays" / "contact_sheet.jpg").write_bytes(b"\xff\xd8jpg")
    return root


def test_overlay_files_finds_the_contact_sheet_and_each_stages_images(tmp_path):
    sheet, stages = history.overlay_files(_run_with_overlays(tmp_path))
    assert sheet == tmp_path / "overlays" / "contact_sheet.jpg"
    assert [s for s, _ in stages] == ["coarse", "fine", "initial"]
    assert all(p.suffix == ".jpg" for _, p in stages)
    assert history.overlay_files(tmp_path / "nothing") == (None, [])


def test_publish_overlays_creates_the_image_markdown_and_the_stage_links(tmp_path, monkeypatch):
    made: list[tuple[str, str]] = []
    monkeypatch.setattr(history, "create_markdown_artifact", lambda md, **kw: made.append(("md", md)) or "m")
    monkeypatch.setattr(history, "create_link_artifact", lambda uri, **kw: made.append(("link", uri)) or "l")
    ids = history._publish_overlays(_run_with_overlays(tmp_path), "run-1")
    md = [m for k, m in made if k == "md"]
    links = [u for k, u in made if k == "link"]
    assert len(md) == 1 and md[0].startswith("![") and "contact_sheet.jpg" in md[0]
    assert len(links) == 3 and links[0].endswith("/overlays/coarse")
    assert ids == {"contact_sheet": "m", "overlays": "3"}
