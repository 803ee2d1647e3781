"""Content hashes used by artifacts and cache keys."""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Iterable
from pathlib import Path

Stamp = tuple[int, int, int, int]
"""What ``os.stat`` says about a file's bytes: (size, mtime_ns, ctime_ns, inode). Any write, replace
or ``touch`` changes it; ctime cannot be set back from user space, so a file with an unchanged stamp
has unchanged bytes (short of a clock change)."""

# (real path, stamp) -> sha256: a file is hashed once per process while it does not change.
_MEMO: dict[tuple[str, Stamp], str] = {}
_MEMO_LOCK = threading.Lock()
_MEMO_MAX = 100_000


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_tree(root: str | Path, pattern: str = "*") -> str:
    """Hash of a folder: relative names and file contents, in sorted order (each file through
    ``sha256_known``: a folder whose files did not change is not read again in this process)."""
    root = Path(root)
    h = hashlib.sha256()
    for p in sorted(q for q in root.rglob(pattern) if q.is_file()):
        h.update(str(p.relative_to(root)).encode())
        h.update(sha256_known(p).encode())
    return h.hexdigest()


def stamp_of(st: os.stat_result) -> Stamp:
    return (st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)


def file_stamp(path: str | Path) -> Stamp | None:
    """The file's stamp, or None when it is not a regular file."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return stamp_of(st) if os.path.isfile(path) else None


def sha256_stamped(path: str | Path) -> tuple[str, Stamp | None]:
    """sha256 of a file and the stamp it had while being hashed (None if it changed meanwhile).

    Memoised by (path, stamp), so a big file that has not changed is read once per process.
    """
    key_path = os.path.realpath(path)
    before = file_stamp(key_path)
    if before is not None:
        with _MEMO_LOCK:
            known = _MEMO.get((key_path, before))
        if known is not None:
            return known, before
    digest = sha256_file(key_path)
    after = file_stamp(key_path)
    if before is None or after != before:
        return digest, None  # written while we read it: the stamp cannot vouch for these bytes
    with _MEMO_LOCK:
        if len(_MEMO) >= _MEMO_MAX:  # a long-lived service: forget rather than grow without bound
            _MEMO.clear()
        _MEMO[(key_path, before)] = digest
    return digest, before


def sha256_sources(roots: Iterable[str | Path], suffixes: tuple[str, ...] = (".py", ".c", ".h")) -> str:
    """Hash of every source file (by suffix) under ``roots``: relative names and bytes, sorted.

    Caches and compiled files (``__pycache__``, ``.so``) are not source and are left out, so the
    hash is the same in every process and on every machine with the same source tree.
    """
    h = hashlib.sha256()
    for root in roots:
        root = Path(root)
        files = sorted(
            p
            for p in root.rglob("*")
            if p.suffix in suffixes and p.is_file() and "__pycache__" not in p.parts
        )
        h.update(f"root:{root.name}\n".encode())
        for p in files:
            h.update(f"{p.relative_to(root).as_posix()}\n".encode())
            h.update(sha256_file(p).encode())
    return h.hexdigest()


def sha256_known(path: str | Path) -> str:
    """sha256 of a file, read once per process while its stamp does not change (``sha256_stamped``).
    A stage's batches each key their inputs: with ``sha256_file`` every batch re-read every depth map
    (the N = 100 scale run's M0 stage: 4.7 s a batch, 13 batches, cost growing as N squared)."""
    return sha256_stamped(path)[0]
