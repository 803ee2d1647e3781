"""Base class for stage configs: strict, documented fields, one docstring per field."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, ValidationError

UnitFloat = Annotated[float, Field(ge=0, le=1)]
"""A number in [0, 1] (fractions, pixel values in [0, 1])."""


class StageConfig(BaseModel):
    """Every numeric knob of a stage is a named, documented field of a subclass."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, validate_assignment=True)


def error_lines(e: ValidationError, source: str | Path | None = None) -> list[str]:
    """One line per validation error: ``fine.iterations: Input should be ... (got -5, in c.yaml)``."""
    lines = []
    for err in e.errors():
        loc = "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in err["loc"]).lstrip(".") or "value"
        msg = "is not a setting here (misspelt?)" if err["type"] == "extra_forbidden" else err["msg"]
        got = repr(err.get("input"))
        got = got if len(got) <= 60 else got[:57] + "..."
        where = f", in {source}" if source else ""
        lines.append(f"{loc}: {msg} (got {got}{where})")
    return lines
