"""Typed artifacts: what crosses a stage boundary.

A stage writes its outputs into the run folder and returns one of these small models. They name
the files (path relative to the run folder, sha256, size) and carry summary numbers; they never
hold arrays. Because they are plain pydantic models with content hashes, Prefect cache keys built
from them are stable and a re-run with the same inputs is free.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from bim_align.hashing import Stamp, file_stamp, sha256_bytes, sha256_stamped

Matrix4 = list[list[float]]


class FileRef(BaseModel):
    """One file an artifact names."""

    model_config = ConfigDict(extra="forbid")
    path: str
    """Path relative to the run folder (absolute when the file lives outside it)."""
    sha256: str
    """Hex sha256 of the file's bytes when the artifact was made."""
    bytes: int
    """File size in bytes."""
    stamp: Stamp | None = None
    """(size, mtime_ns, ctime_ns, inode) when hashed: while the file keeps it, it is not re-hashed."""

    @classmethod
    def of(cls, path: str | Path, root: str | Path | None = None) -> FileRef:
        p = Path(path)
        rel = str(p)
        if root is not None:
            try:
                rel = str(p.resolve().relative_to(Path(root).resolve()))
            except ValueError:
                rel = str(p.resolve())
        digest, stamp = sha256_stamped(p)
        return cls(path=rel, sha256=digest, bytes=stamp[0] if stamp else p.stat().st_size, stamp=stamp)

    def resolve(self, root: str | Path) -> Path:
        p = Path(self.path)
        return p if p.is_absolute() else Path(root) / p

    def current_sha256(self, root: str | Path) -> str | None:
        """sha256 of the file as it is now, None when it is gone; an unchanged stamp vouches for the
        recorded hash, anything else (a rewrite, a copy, a touch) is hashed again."""
        p = self.resolve(root)
        now = file_stamp(p)
        if now is None:
            return None
        if self.stamp is not None and tuple(self.stamp) == now:
            return self.sha256
        return sha256_stamped(p)[0]


class Artifact(BaseModel):
    """Base of every stage artifact."""

    model_config = ConfigDict(extra="forbid")
    run_dir: str
    """The run folder the relative file paths refer to."""
    files: dict[str, FileRef] = Field(default_factory=dict)
    """Named output files."""
    summary: dict[str, Any] = Field(default_factory=dict)
    """Summary numbers a person or a report reads (counts, errors, timings)."""
    wall_s: float = 0.0
    """Wall time the stage took, in seconds."""

    def path(self, key: str) -> Path:
        """Absolute path of the named file."""
        return self.files[key].resolve(self.run_dir)

    def add_file(self, key: str, path: str | Path) -> None:
        self.files[key] = FileRef.of(path, self.run_dir)

    def changed_files(self) -> dict[str, str]:
        """The named files that no longer hold what this artifact recorded: key -> 'missing' or 'changed'."""
        out: dict[str, str] = {}
        for key, ref in self.files.items():
            now = ref.current_sha256(self.run_dir)
            if now != ref.sha256:
                out[key] = "missing" if now is None else "changed"
        return out

    def content_hash(self) -> str:
        """Hash of what this artifact stands for: its files' contents and its summary.

        Independent of the run folder's location, so two runs over identical inputs share keys.
        """
        payload = {
            "type": type(self).__name__,
            "files": {k: v.sha256 for k, v in sorted(self.files.items())},
            "fields": self.model_dump(mode="json", exclude={"run_dir", "files", "wall_s"}),
        }
        return sha256_bytes(json.dumps(payload, sort_keys=True, default=str).encode())

    def write_json(self, path: str | Path) -> None:
        Path(path).write_text(self.model_dump_json(indent=2))

    @classmethod
    def read_json(cls, path: str | Path):
        return cls.model_validate_json(Path(path).read_text())


# --- survey ---------------------------------------------------------------------------------------


class ImageRecord(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    """File name as given (COLMAP image names are these)."""
    sha256: str
    width: int
    height: int
    bytes: int
    focal_px: float | None = None
    """Focal length in pixels from EXIF, when present (an SfM prior)."""
    timestamp: float | None = None
    """Capture time in seconds (MCAP log time or EXIF), when known."""


class SkippedFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    reason: str


class GpsFix(BaseModel):
    model_config = ConfigDict(extra="forbid")
    t: float
    """Time in seconds since the epoch."""
    latitude: float
    longitude: float
    altitude: float
    image: str | None = None
    """The image nearest in time, when matched."""


class SurveyArtifact(Artifact):
    """The photos of one survey: ``survey.json``."""

    image_dir: str
    """Folder the images are read from (absolute)."""
    source: Literal["folder", "mcap", "synthetic"] = "folder"
    images: list[ImageRecord] = Field(default_factory=list)
    skipped: list[SkippedFile] = Field(default_factory=list)
    gps: list[GpsFix] = Field(default_factory=list)


# --- reconstruction -------------------------------------------------------------------------------


class ReconstructionArtifact(Artifact):
    """COLMAP SfM model in ``sfm/``."""

    registered: int = 0
    total: int = 0
    points: int = 0
    mean_reprojection_error_px: float = 0.0
    mean_track_length: float = 0.0
    unregistered: list[str] = Field(default_factory=list)


class DenseCloudArtifact(Artifact):
    """``dense/dense.ply`` and the per-view depth maps it was fused from."""

    method: str = ""
    """'patch_match_cuda' (COLMAP) or 'torch_mvs' (ours, CPU)."""
    n_points: int = 0
    depth_dir: str = ""
    """Folder (relative to the run folder) of per-image depth maps, ``<stem>.npy`` in metres of SfM units."""


class BuildingCloudArtifact(Artifact):
    """``dense/building.ply``: the largest DBSCAN cluster after ground removal."""

    n_points: int = 0
    eps: float = 0.0
    n_clusters: int = 0
    cluster_sizes: list[int] = Field(default_factory=list)
    ground_plane: list[float] | None = None
    """Ground plane (a, b, c, d) with unit normal pointing to the cameras, when one was removed."""


class BimArtifact(Artifact):
    """The BIM as a triangle mesh in its own frame: ``bim/bim.ply`` plus per-face element ids."""

    sources: list[str] = Field(default_factory=list)
    units: str = "unknown"
    alpha_cm_per_bim_unit: float | None = None
    n_faces: int = 0
    n_vertices: int = 0
    n_elements: int = 0
    bounds: list[list[float]] = Field(default_factory=list)
    up_axis: str | None = None
    """The BIM's up axis ('z', 'y', '-y', ...) when known: IFC is z; mesh files take BimConfig.up_axis or site.json."""


class InitCandidate(BaseModel):
    model_config = ConfigDict(extra="allow")
    rotation_index: int
    score: float


class AlignmentArtifact(Artifact):
    """``alignment.json``: every stage matrix is the full BIM->SfM similarity after that stage."""

    bim_to_sfm: Matrix4
    stages: dict[str, Matrix4] = Field(default_factory=dict)
    scale: float = 1.0
    units: dict[str, Any] = Field(default_factory=dict)
    init_candidates: list[InitCandidate] = Field(default_factory=list)
    init_search: dict[str, Any] = Field(default_factory=dict)
    """How the initial matrix was chosen: method "pca24" (the paper's 24 candidates) or "up_yaw"."""
    history: dict[str, Any] = Field(default_factory=dict)
    """Per-stage optimisation traces (loss, Sim(3) parameters), for reports."""


class PriorsArtifact(Artifact):
    """Masks and depth under ``priors/``."""

    segmenter: str = ""
    depth_source: str = ""
    mask_dirs: dict[str, str] = Field(default_factory=dict)
    """'M0', 'M1', 'M3' -> folder relative to the run folder."""
    depth_dir: str = ""
    dropped_depth_views: dict[str, str] = Field(default_factory=dict)
    """Image name -> why its depth calibration was rejected."""


class StageMetrics(BaseModel):
    model_config = ConfigDict(extra="allow")
    rmse_px: dict[str, float] = Field(default_factory=dict)
    """'mean', 'median', 'p95' over images of per-image 2D RMSE."""
    rmse_cm: dict[str, float] = Field(default_factory=dict)
    per_image_px: dict[str, float] = Field(default_factory=dict)
    per_image_cm: dict[str, float] = Field(default_factory=dict)
    n_points: int = 0
    n_unregistered: int = 0
    n_ray_misses: int = 0


class MetricsArtifact(Artifact):
    """``metrics.json``: per stage (init, icp, coarse, fine, manual, oracle)."""

    stages: dict[str, StageMetrics] = Field(default_factory=dict)


class ReportArtifact(Artifact):
    """``report.md``/``report.html`` and the overlays."""

    overlays: list[str] = Field(default_factory=list)
