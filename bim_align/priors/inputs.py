"""What the priors stages read: point clouds, the BIM mesh, photos, upstream files, and their input hashes."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np

from bim_align.artifacts import ReconstructionArtifact, SurveyArtifact
from bim_align.cameras import Camera
from bim_align.errors import InputError
from bim_align.hashing import sha256_bytes, sha256_known
from bim_align.io.images import budget_size, read_image
from bim_align.priors.segmentation import fit_camera
from bim_align.run_folder import RunFolder, write_json_atomic


def read_points(path: str | Path) -> np.ndarray:
    import open3d as o3d

    p = Path(path)
    if not p.is_file():
        raise InputError(f"point cloud {p} is missing: rerun the stage that writes it")
    pts = np.asarray(o3d.io.read_point_cloud(str(p)).points, np.float64)
    if len(pts) == 0:
        raise InputError(f"point cloud {p} has no points")
    return pts


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise InputError(f"BIM mesh {p} is missing: rerun the BIM stage")
    m = trimesh.load(str(p), force="mesh", process=False)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def artifact_file(art: Any, key: str, contract: Path) -> Path:
    """The file an upstream artifact names under ``key``, else its run folder's contract path (no guessing)."""
    files = getattr(art, "files", {}) or {}
    return art.path(key) if key in files else contract


def sfm_dir(recon: ReconstructionArtifact) -> Path:
    p = artifact_file(recon, "images", RunFolder(Path(recon.run_dir)).sfm_dir / "images.bin")
    return p.parent


def working_camera(cam: Camera, max_long_side: int | None) -> Camera:
    """The SfM camera scaled to the priors' working size (long side at most ``max_long_side``; lens kept)."""
    w, h = budget_size(cam.width, cam.height, max_long_side)
    return fit_camera(cam, (h, w))


def load_image(survey: SurveyArtifact, name: str, cam: Camera | None) -> np.ndarray:
    """RGB uint8 at the camera's resolution, decoded straight to it (``io.images.read_image``)."""
    return read_image(Path(survey.image_dir) / name, (cam.width, cam.height) if cam is not None else None)


class InputIndex:
    """``priors/index.json``: output key -> hash of the inputs it was made from.

    Batches of one stage may write it at the same time (mapped tasks): every write re-reads the file
    under an ``flock`` and adds this process's entries, so none is lost."""

    def __init__(self, path: Path):
        self.path = path
        self.data: dict[str, str] = self._read()
        self.mine: dict[str, str] = {}

    def _read(self) -> dict[str, str]:
        return json.loads(self.path.read_text()) if self.path.is_file() else {}

    @contextlib.contextmanager
    def _locked(self) -> Iterator[None]:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path.with_name(self.path.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing drops the flock

    def fresh(self, key: str, h: str, *outputs: Path) -> bool:
        return self.data.get(key) == h and all(p.is_file() for p in outputs)

    def set(self, key: str, h: str) -> None:
        self.data[key] = self.mine[key] = h
        self.save()  # after every image: an interrupted stage keeps what it finished

    def save(self) -> None:
        with self._locked():
            self.data = {**self._read(), **self.mine}
            write_json_atomic(self.path, dict(sorted(self.data.items())))


def dense_seen(run: RunFolder, stem: str, shape: tuple[int, ...]) -> np.ndarray:
    """Pixels the dense stage measured a depth for (its depth map > 0); everywhere when there is no map."""
    p = run.dense_dir / "depth" / f"{stem}.npy"
    if not p.is_file():
        return np.ones(shape, bool)
    z = np.load(p)
    if z.shape != tuple(shape):
        z = cv2.resize(z.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)
    return np.isfinite(z) & (z > 0)


def input_hash(*parts: Any) -> str:
    return sha256_bytes(json.dumps(parts, sort_keys=True, default=str).encode())


def file_hash(p: Path | None) -> str:
    return sha256_known(p) if p is not None and p.is_file() else "none"


_T = TypeVar("_T")
_SHARED: dict[str, tuple[str, Any]] = {}
_SHARED_LOCK = threading.Lock()


def shared(kind: str, key: str, build: Callable[[], _T]) -> _T:
    """What every batch of a per-image stage shares (the SfM model, a segmenter's mesh, the posed BIM),
    built once per process and ``kind`` while ``key`` (a hash of everything it is built from, files
    through the process's stamp memo ``hashing.sha256_known``) does not change; only the last key's
    object is kept. Built per batch, they cost 5-12 s a batch on the N = 100 scale survey (13 batches),
    and that cost grows with the survey: the stage grew as N squared. Batches on the thread runner
    share it (built under a lock); a process of its own (Dask, a subprocess) builds its own."""
    with _SHARED_LOCK:
        known = _SHARED.get(kind)
        if known is not None and known[0] == key:
            return known[1]
        value = build()
        _SHARED[kind] = (key, value)
        return value
