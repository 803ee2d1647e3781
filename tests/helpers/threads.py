"""A thread whose exception (a failed assert included) reaches the test that joins it."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class CheckedThread(threading.Thread):
    """``threading.Thread`` whose ``join`` re-raises what its target raised (a plain thread only prints it)."""

    def __init__(self, target: Callable[..., Any], args: tuple = (), kwargs: dict | None = None) -> None:
        super().__init__(target=target, args=args, kwargs=kwargs or {}, daemon=True)
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            super().run()
        except BaseException as e:  # noqa: BLE001 - handed to the joining test
            self.error = e

    def join(self, timeout: float | None = None) -> None:
        super().join(timeout)
        if self.is_alive():
            raise TimeoutError(f"thread {self.name} still running after {timeout} s")
        if self.error is not None:
            raise self.error
