"""The shared test helpers themselves: a helper that cannot fail would let every test using it pass."""

from __future__ import annotations

import numpy as np
import pytest
from helpers.geometry import look_at_camera
from helpers.threads import CheckedThread


def test_checked_thread_hands_its_failure_to_join():
    def boom() -> None:
        raise AssertionError("inside the thread")

    t = CheckedThread(target=boom)
    t.start()
    with pytest.raises(AssertionError, match="inside the thread"):
        t.join(5)
    ok = CheckedThread(target=lambda: None)
    ok.start()
    ok.join(5)  # no error: nothing raised


def test_look_at_camera_sees_its_target_at_the_principal_point():
    cam = look_at_camera("a.jpg", [10.0, -4.0, 6.0], [1.0, 2.0, 0.5], f=300.0, width=320, height=240)
    uv, depth = cam.project(np.array([[1.0, 2.0, 0.5], [1.0, 2.0, 3.5]]))
    np.testing.assert_allclose(uv[0], [160.0, 120.0], atol=1e-9)
    assert depth[0] == pytest.approx(np.linalg.norm([9.0, -6.0, 5.5]))
    assert uv[1, 1] < 120.0  # a point above the target is higher in the image (y down)
