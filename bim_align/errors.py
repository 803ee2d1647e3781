"""Error types. ``InputError`` marks deterministic failures caused by bad input: retrying cannot help."""

from __future__ import annotations


class BimAlignError(Exception):
    """Base class of every error the library raises on purpose."""


class InputError(BimAlignError):
    """The input (an image folder, a BIM file, a model file, a config) is unusable.

    The message names the input and says what to do. Services must not retry these.
    """


class StageError(BimAlignError):
    """A stage ran but could not produce a usable result (e.g. SfM registered too few images)."""


class DivergenceError(StageError):
    """An optimisation diverged (NaN, scale collapse, loss blow-up) and restarts were exhausted."""
