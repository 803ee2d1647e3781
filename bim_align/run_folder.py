"""The run folder (the output contract in ARCHITECTURE.md) and ``run.json``.

Stages write through ``RunFolder`` so a failed stage never destroys a finished one: outputs are
written to a temporary sibling and renamed into place (``atomic_dir``/``atomic_file``), and
``run.json`` records each stage's status and wall time as it goes.
"""

from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import time
import uuid
from collections.abc import Iterator
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

_VERSIONED = (
    "bim-align", "numpy", "torch", "pycolmap", "open3d-cpu", "open3d", "trimesh", "prefect", "pydantic",
    "onnxruntime", "opencv-python-headless", "ifcopenshell", "gsplat",
)


def package_versions() -> dict[str, str]:
    out: dict[str, str] = {"python": platform.python_version()}
    for name in _VERSIONED:
        with contextlib.suppress(metadata.PackageNotFoundError):
            out[name] = metadata.version(name)
    return out


class RunFolder:
    """Paths of one run's outputs, and its ``run.json`` log."""

    def __init__(self, root: str | Path):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)

    # contract paths
    @property
    def run_json(self) -> Path: return self.root / "run.json"
    @property
    def survey_json(self) -> Path: return self.root / "survey.json"
    @property
    def sfm_dir(self) -> Path: return self.root / "sfm"
    @property
    def dense_dir(self) -> Path: return self.root / "dense"
    @property
    def dense_ply(self) -> Path: return self.dense_dir / "dense.ply"
    @property
    def building_ply(self) -> Path: return self.dense_dir / "building.ply"
    @property
    def priors_dir(self) -> Path: return self.root / "priors"
    def mask_dir(self, name: str) -> Path: return self.priors_dir / "masks" / name
    @property
    def depth_dir(self) -> Path: return self.priors_dir / "depth"
    @property
    def alignment_json(self) -> Path: return self.root / "alignment.json"
    @property
    def aligned_bim_ply(self) -> Path: return self.root / "aligned_bim.ply"
    @property
    def overlays_dir(self) -> Path: return self.root / "overlays"
    @property
    def metrics_json(self) -> Path: return self.root / "metrics.json"
    @property
    def report_md(self) -> Path: return self.root / "report.md"
    @property
    def report_html(self) -> Path: return self.root / "report.html"
    @property
    def progress_dir(self) -> Path: return self.root / "progress"
    @property
    def bim_frame_dir(self) -> Path: return self.root / "bim_frame"
    @property
    def work_dir(self) -> Path:
        """Scratch space of stages (databases, undistorted images); not part of the contract."""
        return self.root / "work"

    # run.json
    def read_log(self) -> dict[str, Any]:
        if self.run_json.is_file():
            try:
                return json.loads(self.run_json.read_text())
            except json.JSONDecodeError:
                return {}
        return {}

    def write_log(self, data: dict[str, Any]) -> None:
        write_json_atomic(self.run_json, data)

    def start(self, config: Any, device: str, extra: dict[str, Any] | None = None) -> None:
        """Record the resolved config, package versions and device. Keeps earlier stage records."""
        log = self.read_log()
        cfg = config.model_dump(mode="json") if hasattr(config, "model_dump") else config
        log.update({
            "started": datetime.now(timezone.utc).isoformat(),
            "config": cfg,
            "seed": cfg.get("seed") if isinstance(cfg, dict) else None,
            "versions": package_versions(),
            "device": device,
            "host": {"platform": platform.platform(), "cpus": os.cpu_count()},
        })
        log.setdefault("stages", {})
        if extra:
            log.update(extra)
        self.write_log(log)

    def record_stage(self, name: str, status: str, wall_s: float, **info: Any) -> None:
        log = self.read_log()
        log.setdefault("stages", {})[name] = {"status": status, "wall_s": round(wall_s, 3), **info}
        self.write_log(log)

    def note(self, **info: Any) -> None:
        """Add top-level facts to run.json (e.g. which segmenter and depth source were used)."""
        log = self.read_log()
        for k, v in info.items():
            if isinstance(v, dict) and isinstance(log.get(k), dict):
                log[k].update(v)
            else:
                log[k] = v
        self.write_log(log)

    @contextlib.contextmanager
    def stage(self, name: str) -> Iterator[dict[str, Any]]:
        """Time a stage and record 'ok' or 'failed' with the error in run.json."""
        info: dict[str, Any] = {}
        t0 = time.perf_counter()
        try:
            yield info
        except BaseException as e:
            self.record_stage(name, "failed", time.perf_counter() - t0, error=f"{type(e).__name__}: {e}", **info)
            raise
        self.record_stage(name, "ok", time.perf_counter() - t0, **info)


def write_json_atomic(path: str | Path, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    os.replace(tmp, path)


@contextlib.contextmanager
def atomic_file(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path; on success it replaces ``path``, on failure ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary folder; on success it replaces ``path`` whole, on failure ``path`` stays."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir()
    try:
        yield tmp
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.old")
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
