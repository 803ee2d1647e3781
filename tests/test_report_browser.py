"""The report renders in headless Chromium and every image in it loads (needs Debian's chromium)."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_report_support import fixture_metrics, make_box_run

from bim_align.evaluate.report import write_report

CHROMIUM = Path("/usr/bin/chromium")
pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not CHROMIUM.exists(), reason="headless Chromium not installed: run `bash scripts/install-browser.sh`"
    ),
]


def _chromium(page: Path, profile: Path, *extra: str) -> subprocess.CompletedProcess:
    cmd = [
        str(CHROMIUM),
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--hide-scrollbars",
        f"--user-data-dir={profile}",
        "--allow-file-access-from-files",
        # Virtual time lets the load event (and the page's image check) run before the dump.
        "--virtual-time-budget=10000",
        *extra,
        page.resolve().as_uri(),
    ]
    return subprocess.run(cmd, check=False, capture_output=True, text=True, timeout=120)


def _image_check(dom: str) -> tuple[int, int]:
    m = re.search(r'id="image-check" data-loaded="(-?\d+)" data-total="(-?\d+)"', dom)
    assert m, "the page's image check did not run"
    return int(m.group(1)), int(m.group(2))


@pytest.fixture(scope="module")
def report_run(tmp_path_factory):
    d = make_box_run(tmp_path_factory.mktemp("browser"), n_views=6)
    d["run"].metrics_json.write_text(json.dumps(fixture_metrics(d)))
    write_report(d["run"].root)
    return d


def test_report_images_load_in_chromium(report_run, tmp_path):
    run = report_run["run"]
    n_img = len(re.findall(r"<img ", run.report_html.read_text()))
    assert n_img == 4 + 1 + 4 * 6  # plots, contact sheet, (3 stages + oracle) x 6 overlays
    res = _chromium(run.report_html, tmp_path / "profile", "--dump-dom")
    assert res.returncode == 0, res.stderr[-2000:]
    assert _image_check(res.stdout) == (n_img, n_img)
    assert "Ours (fine alignment)" in res.stdout
    # A missing overlay must show up as a broken image: the check can fail.
    victim = run.root / "overlays" / "fine" / "0002.jpg"
    victim.rename(victim.with_suffix(".bak"))
    try:
        res = _chromium(run.report_html, tmp_path / "profile2", "--dump-dom")
        assert _image_check(res.stdout) == (n_img - 1, n_img)
    finally:
        victim.with_suffix(".bak").rename(victim)


def test_report_screenshot_is_not_blank(report_run, tmp_path):
    shot = tmp_path / "report.png"
    res = _chromium(
        report_run["run"].report_html, tmp_path / "profile", "--window-size=1280,2400", f"--screenshot={shot}"
    )
    assert res.returncode == 0 and shot.is_file(), res.stderr[-2000:]
    img = cv2.imread(str(shot))
    assert img.shape[:2] == (2400, 1280)
    # Not a blank page: dark text and coloured plot pixels over a white background.
    grey = img.mean(axis=2)
    assert (grey > 245).mean() > 0.4 and (grey < 100).mean() > 0.002
    sat = img.max(axis=2).astype(int) - img.min(axis=2)
    assert (sat > 80).mean() > 0.002
    assert np.std(grey) > 20
