"""The report's 3D view of elements.glb loads in headless Chromium, offline, with no console errors."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from test_progress_support import make_progress_run

from bim_align.evaluate.report import write_report

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="headless Chromium not installed: run `bash scripts/install-browser.sh`"
    ),
]


def _dump(page: Path, profile: Path) -> str:
    # --enable-unsafe-swiftshader: software WebGL without the browser's deprecation notice.
    cmd = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--enable-unsafe-swiftshader",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        f"--user-data-dir={profile}",
        "--virtual-time-budget=15000",
        "--dump-dom",
        page.resolve().as_uri(),
    ]
    res = subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr[-2000:]
    return res.stdout


def _viewer_check(dom: str) -> tuple[str, int, str]:
    tag = re.search(r'<span id="viewer-check"[^>]*>', dom)
    assert tag, "the page's viewer check is missing"
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', tag.group(0)))
    return attrs["data-state"], int(attrs["data-errors"]), attrs.get("data-last-error", "")


def test_viewer_loads_the_model_without_console_errors(tmp_path: Path) -> None:
    run = make_progress_run(tmp_path)
    write_report(run.root, overlays=False, export=False)
    state, errors, last = _viewer_check(_dump(run.report_html, tmp_path / "profile"))
    assert (state, errors) == ("loaded", 0), last


def test_viewer_check_fails_on_a_broken_model(tmp_path: Path) -> None:
    run = make_progress_run(tmp_path)
    (run.progress_dir / "elements.glb").write_bytes(b"glTF not really a model")
    write_report(run.root, overlays=False, export=False)
    state, errors, _ = _viewer_check(_dump(run.report_html, tmp_path / "profile"))
    assert state == "error" and errors >= 1
