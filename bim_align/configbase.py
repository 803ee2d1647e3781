"""Base class for stage configs: strict, documented fields, one docstring per field."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class StageConfig(BaseModel):
    """Every numeric knob of a stage is a named, documented field of a subclass."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True, validate_assignment=True)
