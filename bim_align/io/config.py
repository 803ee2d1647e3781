"""Configs of the inputs: their limits, checked before any expensive stage (``bim_align.preflight``), and how
the BIM is read."""

from __future__ import annotations

from typing import Any

from pydantic import Field, model_validator

from bim_align.configbase import StageConfig


class InputConfig(StageConfig):
    max_image_megapixels: float = Field(200.0, gt=0)
    """Photos above this many megapixels (read from the file header, never decoded) are refused."""
    max_zip_uncompressed_mb: float = Field(2000.0, gt=0)
    """An IFC-ZIP whose IFC would unpack to more than this many MB is refused before extraction."""
    max_zip_ratio: float = Field(100.0, gt=1)
    """An IFC-ZIP entry expanding more than this many times its compressed size is refused (a zip bomb)."""
    min_bim_extent_m: float = Field(1.0, gt=0)
    """A BIM whose largest extent is shorter than this, in metres of its units, is refused (units wrong?)."""
    max_bim_extent_m: float = Field(2000.0, gt=0)
    """A BIM whose largest extent is longer than this, in metres of its units, is refused (units wrong?)."""

    @model_validator(mode="after")
    def _ordered(self) -> InputConfig:
        if self.min_bim_extent_m >= self.max_bim_extent_m:
            raise ValueError("min_bim_extent_m must be smaller than max_bim_extent_m")
        return self

    @property
    def max_image_pixels(self) -> int:
        return int(self.max_image_megapixels * 1e6)

    @property
    def max_zip_bytes(self) -> int:
        return int(self.max_zip_uncompressed_mb * 1e6)


class BimConfig(StageConfig):
    include_classes: list[str] = []
    """IFC classes to keep (empty: all)."""
    exclude_classes: list[str] = ["IfcOpeningElement", "IfcSpace", "IfcSite", "IfcAnnotation"]
    """IFC classes to drop."""
    exclude_ids: list[str] = []
    """Element GlobalIds to drop (e.g. elements not built yet)."""
    units: str | None = None
    """Units of a mesh file (mm, cm, m); IFC files carry their own."""
    up_axis: str | None = None
    """Up axis of a mesh file ('z', 'y', '-y', ...); IFC is always z, glTF defaults to y (its spec)."""
    reader: str = "auto"
    """BIM reader by name ('ifc', 'mesh' or any registered in ``bim_align.io.bim.BIM_READERS``); 'auto': by
    the file's suffix."""
    reader_options: dict[str, dict[str, Any]] = {}
    """Settings of readers that declare their own (``BimReader.options``), by reader name."""


PRESETS: dict[str, dict[str, dict]] = {
    "quick": {"inputs": {}},
    "default": {"inputs": {}},
    "paper": {"inputs": {}},
}
