"""The correspondences file (ARCHITECTURE "Correspondences"), read and validated.

```json
{"alpha_cm_per_bim_unit": 0.1,
 "correspondences": [{"image": "0000.jpg", "pixel": [812.5, 301.0], "bim": [x, y, z]}],
 "pairs": [{"bim": [x, y, z], "asbuilt": [x, y, z]}],
 "asbuilt_frame": {"sfm_from_frame": [[4x4]]}  |  {"cameras": "cameras.json"}     (optional, added)}
```

``asbuilt_frame`` (an added, optional field) says which frame the ``asbuilt`` points of ``pairs``
are in, because the run's SfM frame is arbitrary:

* absent, and no ``cameras.json`` beside the file: the points are in the run's SfM frame (someone
  picked them in this reconstruction);
* ``{"sfm_from_frame": 4x4}``: a known similarity maps them into the SfM frame;
* ``{"cameras": "PATH"}`` (relative to the correspondences file): they are in the frame of those
  cameras (a ``cameras.json`` of ``Camera.to_json`` records, e.g. a synthetic survey's ground
  truth or a total-station-registered pose set); the evaluation fits SfM <- that frame with
  ``fit_sim3_cameras`` on the images both know.
* absent, but a ``cameras.json`` of that form lies beside the file (a synthetic survey folder):
  treated as ``{"cameras": "cameras.json"}``.
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from bim_align.configbase import error_lines
from bim_align.errors import InputError

Matrix4 = list[list[float]]


class Correspondence(BaseModel):
    model_config = ConfigDict(extra="allow")
    image: str
    pixel: list[float]
    """Annotated pixel (x, y), pixel centres at +0.5."""
    bim: list[float]
    """The BIM point (BIM frame and units) the pixel shows."""

    @field_validator("pixel")
    @classmethod
    def _two(cls, v: list[float]) -> list[float]:
        if len(v) != 2:
            raise ValueError("pixel must be [x, y]")
        return v

    @field_validator("bim")
    @classmethod
    def _three(cls, v: list[float]) -> list[float]:
        if len(v) != 3:
            raise ValueError("bim must be [x, y, z]")
        return v


class PointPair(BaseModel):
    model_config = ConfigDict(extra="allow")
    bim: list[float]
    asbuilt: list[float]


class AsbuiltFrame(BaseModel):
    model_config = ConfigDict(extra="forbid")
    sfm_from_frame: Matrix4 | None = None
    """Similarity mapping the pairs' as-built frame into the SfM frame."""
    cameras: str | None = None
    """cameras.json of the pairs' frame (relative to the correspondences file)."""


class Correspondences(BaseModel):
    model_config = ConfigDict(extra="allow")
    alpha_cm_per_bim_unit: float
    correspondences: list[Correspondence] = Field(default_factory=list)
    pairs: list[PointPair] = Field(default_factory=list)
    asbuilt_frame: AsbuiltFrame | None = None
    source: str | None = None
    """Where the file was read from (set by ``load_correspondences``)."""

    def cameras_path(self) -> Path | None:
        """The cameras.json the pairs' frame is defined by, if any (explicit or beside the file)."""
        base = Path(self.source).parent if self.source else Path(".")
        if self.asbuilt_frame is not None:
            return (base / self.asbuilt_frame.cameras) if self.asbuilt_frame.cameras else None
        cand = base / "cameras.json"
        return cand if self.source and _is_cameras_json(cand) else None


def _is_cameras_json(path: Path) -> bool:
    if not path.is_file():
        return False
    try:
        d = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return (
        isinstance(d, dict)
        and isinstance(d.get("cameras"), list)
        and all(isinstance(c, dict) and "cam_from_world" in c and "K" in c for c in d["cameras"][:3])
    )


def load_correspondences(path: str | Path) -> Correspondences:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: correspondences file not found")
    try:
        data = json.loads(path.read_text())
        c = Correspondences.model_validate(data)
    except json.JSONDecodeError as e:
        raise InputError(
            f"{path}: not a valid correspondences file (not JSON: {e}); see ARCHITECTURE 'Correspondences'"
        ) from e
    except ValidationError as e:
        raise InputError(
            f"{path}: not a valid correspondences file ({'; '.join(error_lines(e))}); see "
            "ARCHITECTURE 'Correspondences'"
        ) from e
    c.source = str(path.resolve())
    if c.alpha_cm_per_bim_unit <= 0:
        raise InputError(f"{path}: alpha_cm_per_bim_unit must be positive (cm per BIM unit)")
    return c


def load_cameras_json(path: str | Path) -> dict:
    """cameras.json ``{"cameras": [Camera.to_json()...]}`` -> dict[name, Camera]."""
    from bim_align.cameras import Camera

    path = Path(path)
    if not _is_cameras_json(path):
        raise InputError(f"{path}: not a cameras.json ({{'cameras': [Camera.to_json() ...]}})")
    return {c["name"]: Camera.from_json(c) for c in json.loads(path.read_text())["cameras"]}
