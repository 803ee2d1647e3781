"""What a command shows while a run goes: one progress line per stage, and the trainer's steps.

On a terminal a ``rich`` progress display (rich comes with Prefect): the stages done out of those
planned, and a bar for the running stage's steps (coarse/fine training reports them through its
``progress`` callback). Elsewhere (a pipe, a CI log) plain lines: one per finished or left-out
stage, and a step line at each quarter of a training stage. The flow and the tasks report to
``current_display()``, which does nothing unless a command installed a display with ``showing``.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TextIO


def _seconds(s: float) -> str:
    return f"{s:.1f} s" if s < 90 else f"{int(s // 60)} min {s % 60:02.0f} s"


class StageDisplay:
    """The do-nothing display (library use, tests, the service): the interface the flow reports to."""

    def plan(self, stages: Sequence[str]) -> None:
        """The stages this run means to run, in order."""

    def stage_done(self, name: str, status: str, wall_s: float) -> None:
        """Stage ``name`` ended ``status`` (ok, cached, failed) after ``wall_s`` seconds."""

    def stage_not_run(self, name: str, reason: str) -> None:
        """Stage ``name`` was left out, and why."""

    def step(self, name: str, step: int, total: int, info: dict[str, Any] | None = None) -> None:
        """Stage ``name`` is at ``step`` of ``total`` (``info`` may hold the ``loss``)."""

    def close(self) -> None:
        """The run ended."""


class PlainDisplay(StageDisplay):
    """Plain lines for a log: one per stage, and one per quarter of a training stage's steps."""

    def __init__(self, stream: TextIO) -> None:
        self.stream = stream
        self.planned: list[str] = []
        self.done = 0
        self._quarter: dict[str, int] = {}
        self._lock = threading.Lock()

    def _say(self, text: str) -> None:
        with self._lock:  # write, not print: a flow's log_prints would turn a print into a log record
            self.stream.write(text + "\n")
            self.stream.flush()

    def _count(self) -> str:
        return f"[{self.done:>2}/{len(self.planned)}]" if self.planned else f"[{self.done:>2}]"

    def plan(self, stages: Sequence[str]) -> None:
        self.planned = list(stages)

    def stage_done(self, name: str, status: str, wall_s: float) -> None:
        self.done += 1
        self._say(f"{self._count()} {name}: {status} in {_seconds(wall_s)}")

    def stage_not_run(self, name: str, reason: str) -> None:
        if name in self.planned:
            self.planned.remove(name)
        self._say(f"      {name}: not run ({reason})")

    def step(self, name: str, step: int, total: int, info: dict[str, Any] | None = None) -> None:
        quarter = 4 * max(0, step) // max(total, 1)
        if 0 < quarter < 4 and quarter > self._quarter.get(name, 0):
            self._quarter[name] = quarter
            loss = (info or {}).get("loss")
            tail = f", loss {loss:.4g}" if isinstance(loss, (int, float)) else ""
            self._say(f"      {name}: step {step}/{total}{tail}")


class RichDisplay(StageDisplay):
    """A live ``rich`` display on a terminal: overall stages, and the running stage's steps."""

    def __init__(self, stream: TextIO) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.console = Console(file=stream)
        self.progress = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            console=self.console,
            transient=False,
        )
        self.overall = self.progress.add_task("stages", total=None)
        self.steps: dict[str, Any] = {}
        self.planned: list[str] = []
        self.progress.start()

    def plan(self, stages: Sequence[str]) -> None:
        self.planned = list(stages)
        self.progress.update(self.overall, total=len(stages))

    def stage_done(self, name: str, status: str, wall_s: float) -> None:
        self.progress.console.print(f"{name}: {status} in {_seconds(wall_s)}")
        if name in self.steps:
            self.progress.remove_task(self.steps.pop(name))
        self.progress.advance(self.overall)

    def stage_not_run(self, name: str, reason: str) -> None:
        self.progress.console.print(f"{name}: not run ({reason})", style="dim")
        if name in self.planned:  # a stage the plan counted (not one its config already left out)
            self.planned.remove(name)
            self.progress.update(self.overall, total=len(self.planned))

    def step(self, name: str, step: int, total: int, info: dict[str, Any] | None = None) -> None:
        if name not in self.steps:
            self.steps[name] = self.progress.add_task(f"  {name}", total=total)
        loss = (info or {}).get("loss")
        desc = f"  {name}" + (f" (loss {loss:.4g})" if isinstance(loss, (int, float)) else "")
        self.progress.update(self.steps[name], completed=step, total=total, description=desc)

    def close(self) -> None:
        self.progress.stop()


_NOTHING = StageDisplay()
_current: StageDisplay = _NOTHING


def current_display() -> StageDisplay:
    """The display a command installed (``showing``), or one that does nothing."""
    return _current


def display_for(stream: TextIO | None = None) -> StageDisplay:
    """A ``RichDisplay`` when ``stream`` (stdout by default) is a terminal, else a ``PlainDisplay``."""
    stream = stream if stream is not None else sys.stdout
    isatty = getattr(stream, "isatty", None)
    return RichDisplay(stream) if callable(isatty) and isatty() else PlainDisplay(stream)


@contextmanager
def showing(display: StageDisplay) -> Iterator[StageDisplay]:
    """Install ``display`` as the current one for the length of a command."""
    global _current
    previous, _current = _current, display
    try:
        yield display
    finally:
        _current = previous
        display.close()


__all__ = ["PlainDisplay", "RichDisplay", "StageDisplay", "current_display", "display_for", "showing"]
