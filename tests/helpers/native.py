"""Stage-process targets that write the way native libraries do (for log-routing tests)."""

from __future__ import annotations

import os


def write_natively(tag: str) -> None:
    """'<tag> stderr' and '<tag> stdout' straight to fds 2 and 1 (past sys.stderr, as C++ code writes),
    then '<tag> glog' through COLMAP's glog (pycolmap), which writes to fd 2 itself."""
    import pycolmap

    os.write(2, f"{tag} stderr\n".encode())
    os.write(1, f"{tag} stdout\n".encode())
    pycolmap.logging.warning(f"{tag} glog")
