"""The C compositing kernels (``_kernels.c``): compiled with the system C compiler on first use.

Nothing is built at install time, so ``pip install`` is unaffected; the shared objects are cached
under ``$BIM_ALIGN_KERNEL_CACHE`` (default ``~/.cache/bim_align/kernels``) keyed by the source
hash. Without a working ``cc`` (or with ``BIM_ALIGN_NO_CKERNELS=1``) ``load()`` returns None and
the renderer uses its pure-torch compositor instead. ctypes releases the GIL during a call, so
tile ranges run in parallel on Python threads, each a single-threaded worker.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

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
    root = os.environ.get("BIM_ALIGN_KERNEL_CACHE") or Path.home() / ".cache" / "bim_align" / "kernels"
    return Path(root)


def _build(real: str) -> Path | None:
    src = _SRC.read_bytes()
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return None
    defs = [f"-DREAL={real}", f"-DREAL_IS_DOUBLE={int(real == 'double')}", *_arch_flags()]
    key = hashlib.sha256(src + " ".join(_FLAGS + defs + [cc]).encode()).hexdigest()[:16]
    name = f"render_{real}_{key}.so"
    out = _cache_dir() / name
    if out.exists():
        return out
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError:  # read-only home (containers): build into the temp folder instead
        out = Path(tempfile.gettempdir()) / "bim_align_kernels" / name
        if out.exists():
            return out
        out.parent.mkdir(parents=True, exist_ok=True)
    # Build to a temporary name and rename: concurrent processes never load a half-written file.
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        subprocess.run([cc, *_FLAGS, *defs, "-o", tmp, str(_SRC), "-lm"], check=True, capture_output=True,
                       timeout=120)
        os.replace(tmp, out)
    except (OSError, subprocess.SubprocessError):
        Path(tmp).unlink(missing_ok=True)
        return None
    return out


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
            lib.raster_bwd.argtypes = ([_I64] * 6 + [_PTR] * 4 + [_I64, _PTR, _PTR] + [R] * 3 + [_PTR] * 9)
            lib.raster_bwd.restype = None
            lib.project_fwd.argtypes = [_I64, _I64] + [_PTR] * 6 + [_I64, _I64] + [R] * 4 + [_PTR] * 5
            lib.project_fwd.restype = None
            lib.project_bwd.argtypes = [_I64, _I64] + [_PTR] * 5 + [_I64, _I64, R] + [_PTR] * 7
            lib.project_bwd.restype = None
        _libs[dtype] = lib
        return lib


def ptr(t: torch.Tensor) -> int:
    return t.data_ptr()
