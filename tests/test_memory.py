"""The dense stage streams the photos: each decoded on access, straight to the MVS working size, none kept."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

import bim_align.io.images as images_mod
from bim_align.reconstruct.dense import SurveyImages


def test_survey_images_decode_each_photo_reduced_on_access(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    u = np.linspace(0, 255, 1200, dtype=np.float32)
    rgb = np.dstack([np.tile(u, (900, 1)), np.tile(u[::-1], (900, 1)), np.full((900, 1200), 90, np.float32)])
    for n in ("a.jpg", "b.jpg"):
        cv2.imwrite(str(tmp_path / n), rgb.astype(np.uint8)[..., ::-1])
    flags: list[int] = []
    real = cv2.imread
    monkeypatch.setattr(images_mod.cv2, "imread", lambda p, f=cv2.IMREAD_COLOR: flags.append(f) or real(p, f))
    imgs = SurveyImages(tmp_path, ["a.jpg", "b.jpg"], max_long_side=300)
    assert len(imgs) == 2 and list(imgs) == ["a.jpg", "b.jpg"] and flags == []  # nothing decoded up front
    a = imgs["a.jpg"]
    assert a.shape == (225, 300, 3) and flags == [cv2.IMREAD_REDUCED_COLOR_4]
    assert (
        abs(float(a[:, -5:, 2].mean()) - 250) < 6 and abs(float(a[:, :5, 2].mean()) - 5) < 6
    )  # BGR: red rises
    assert "b.jpg" in imgs and "c.jpg" not in imgs and imgs.decoded == 1
    with pytest.raises(KeyError):
        imgs["c.jpg"]
