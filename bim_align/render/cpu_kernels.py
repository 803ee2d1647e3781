"""The C compositing kernels (``_kernels.c``): compiled with the system C compiler on first use.

Nothing is built at install time, so ``pip install`` is unaffected; the shared objects are cached
under ``$BIM_ALIGN_KERNEL_CACHE`` (default ``~/.cache/bim_align/kernels``). Loading a shared object
runs its code, so the cache is a private folder (0700, ours; else a per-user folder in the temp
dir, else a fresh one) and each build is recorded in a sidecar ``render_<real>_<key>.json`` (the
key hashes the source, the flags and the compiler) that names the ``.so`` and its sha256; a
``.so`` is loaded only when the sidecar matches this source and flags and the file still has that
hash. Without a working ``cc`` (or with ``BIM_ALIGN_NO_CKERNELS=1``) ``load()`` returns None and
the renderer uses its pure-torch compositor instead. ctypes releases the GIL during a call, so
tile ranges run in parallel on Python threads, each a single-threaded worker.
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from bim_align.hashing import sha256_bytes, sha256_file
from bim_align.private_folder import UnsafeFolderError, owned_private_file, private_folder

log = logging.getLogger(__name__)
_SRC = Path(__file__).with_name("_kernels.c")
_FLAGS = ["-O3", "-fPIC", "-shared", "-fno-math-errno", "-std=gnu99"]


def _arch_flags() -> list[str]:
    """AVX2/FMA where this CPU has them (the cache key includes the flags, so a different CPU rebuilds)."""
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return []
    flags = set(next((ln.split(":", 1)[1].split() for ln in info.splitlines() if ln.startswith("flags")), []))
    return ["-mavx2", "-mfma"] if {"avx2", "fma"} <= flags else []


_lock = threading.Lock()
_libs: dict[torch.dtype, ctypes.CDLL | None] = {}
_pool: ThreadPoolExecutor | None = None
_pool_pid = -1
_threads = max(1, min(2, os.cpu_count() or 1))

_I64, _PTR = ctypes.c_int64, ctypes.c_void_p


def set_threads(n: int) -> None:
    """Worker threads for one view's compositing (default min(2, cpu_count))."""
    global _threads, _pool
    with _lock:
        _threads = max(1, int(n))
        if _pool is not None:
            _pool.shutdown(wait=False)
            _pool = None


def get_threads() -> int:
    return _threads


def pool() -> ThreadPoolExecutor:
    global _pool, _pool_pid
    with _lock:
        # A forked child (process pools) inherits the executor but not its threads: make a new one.
        if _pool is None or _pool_pid != os.getpid():
            _pool = ThreadPoolExecutor(max_workers=_threads, thread_name_prefix="bim-render")
            _pool_pid = os.getpid()
        return _pool


def _cache_dir() -> Path:
    """A private folder for the compiled kernels (see the module docstring for the order tried)."""
    configured = os.environ.get("BIM_ALIGN_KERNEL_CACHE")
    home_cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "bim_align" / "kernels"
    candidates = [Path(configured)] if configured else [home_cache]
    candidates.append(Path(tempfile.gettempdir()) / f"bim_align_kernels-{os.geteuid()}")
    for folder in candidates:
        try:
            return private_folder(folder, check_parent=True)
        except (OSError, UnsafeFolderError) as e:  # read-only home (containers), or not ours
            log.warning("kernel cache %s is not usable (%s); trying the next place", folder, e)
    # Private to this process (mkdtemp makes it 0700): the kernels are rebuilt next time.
    return Path(tempfile.mkdtemp(prefix="bim_align_kernels-"))


def _verified(meta_path: Path, expect: dict[str, object]) -> Path | None:
    """The ``.so`` the sidecar names, when the sidecar matches ``expect`` and the file its hash."""
    if not owned_private_file(meta_path):
        return None
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or any(meta.get(k) != v for k, v in expect.items()):
        return None
    name = meta.get("so")
    if not isinstance(name, str) or Path(name).name != name:
        return None
    so = meta_path.parent / name
    if not owned_private_file(so) or sha256_file(so) != meta.get("so_sha256"):
        return None
    return so


def _build(real: str) -> Path | None:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    flags = [*_FLAGS, f"-DREAL={real}", f"-DREAL_IS_DOUBLE={int(real == 'double')}", *_arch_flags()]
    expect: dict[str, object] = {"source_sha256": sha256_bytes(_SRC.read_bytes()), "flags": flags, "cc": cc}
    key = sha256_bytes(json.dumps(expect, sort_keys=True).encode())[:16]
    folder = _cache_dir()
    meta_path = folder / f"render_{real}_{key}.json"
    if (so := _verified(meta_path, expect)) is not None:
        return so
    # Build to a temporary name, then publish the .so under its own hash and the sidecar last:
    # a concurrent reader sees either no sidecar or one that names a complete, matching file.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=folder)
    os.close(fd)
    try:
        subprocess.run(
            [cc, *flags, "-o", tmp, str(_SRC), "-lm"], check=True, capture_output=True, timeout=120
        )
        digest = sha256_file(tmp)
        name = f"render_{real}_{key}_{digest[:16]}.so"
        os.chmod(tmp, 0o700)
        os.replace(tmp, folder / name)
        fd, tmp_meta = tempfile.mkstemp(suffix=".json", dir=folder)
        with os.fdopen(fd, "w") as f:
            json.dump({**expect, "so": name, "so_sha256": digest}, f)
        os.replace(tmp_meta, meta_path)
    except (OSError, subprocess.SubprocessError):
        Path(tmp).unlink(missing_ok=True)
        return None
    return _verified(meta_path, expect)


def load(dtype: torch.dtype) -> ctypes.CDLL | None:
    """The kernels for float32 or float64 tensors, or None where they cannot be built."""
    if dtype not in (torch.float32, torch.float64) or os.environ.get("BIM_ALIGN_NO_CKERNELS"):
        return None
    with _lock:
        if dtype in _libs:
            return _libs[dtype]
        real = "float" if dtype == torch.float32 else "double"
        lib = None
        path = _build(real)
        if path is not None:
            try:
                lib = ctypes.CDLL(str(path))
            except OSError:
                lib = None
        if lib is not None:
            R = ctypes.c_float if real == "float" else ctypes.c_double
            lib.bin_prepare.argtypes = [_I64] + [_PTR] * 4 + [_I64] * 3 + [_PTR] * 3
            lib.bin_prepare.restype = _I64
            lib.bin_pairs.argtypes = [_I64, _PTR, _PTR, _I64, _I64, _PTR, _PTR]
            lib.bin_pairs.restype = None
            lib.raster_fwd.argtypes = [_I64] * 6 + [_PTR] * 4 + [_I64, _PTR, _PTR] + [R] * 4 + [_PTR] * 5
            lib.raster_fwd.restype = None
            lib.raster_bwd.argtypes = [_I64] * 6 + [_PTR] * 4 + [_I64, _PTR, _PTR] + [R] * 3 + [_PTR] * 9
            lib.raster_bwd.restype = None
            lib.project_fwd.argtypes = [_I64, _I64] + [_PTR] * 6 + [_I64, _I64] + [R] * 4 + [_PTR] * 5
            lib.project_fwd.restype = None
            lib.project_bwd.argtypes = [_I64, _I64] + [_PTR] * 5 + [_I64, _I64, R] + [_PTR] * 7
            lib.project_bwd.restype = None
        _libs[dtype] = lib
        return lib


def ptr(t: torch.Tensor) -> int:
    return t.data_ptr()
