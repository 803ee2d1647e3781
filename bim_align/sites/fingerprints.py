"""Fingerprints of an upload and of a run's inputs (which version of an upload a run processed)."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from bim_align import __version__
from bim_align.sites.registry import Site
from bim_align.sites.uploads import SurveyState


def upload_files(state: SurveyState) -> list[dict[str, Any]]:
    """The accepted files as read: name, size, mtime (ns). Stored in ``.processed`` to say what was processed."""
    out = []
    for name in state.accepted:
        if name in state.stats:
            size, mtime_ns = state.stats[name]
        else:  # a state built by hand
            st = (Path(state.path) / name).stat()
            size, mtime_ns = st.st_size, st.st_mtime_ns
        out.append({"name": name, "size": int(size), "mtime_ns": int(mtime_ns)})
    return out


def upload_fingerprint(state: SurveyState) -> str:
    """Names, sizes and modification times of a survey's accepted files: changes when the upload does."""
    h = hashlib.sha256()
    for f in upload_files(state):
        h.update(f"{f['name']}\0{f['size']}\0{f['mtime_ns']}\n".encode())
    return h.hexdigest()


def inputs_fingerprint(site: Site, state: SurveyState) -> str:
    """The upload plus everything else a run of it reads: the site's entry, its BIM/config/correspondence
    files (size and mtime) and bim-align's version. A deterministic failure is retried when this changes
    (a new photo, a fixed BIM or config, an upgrade), not every night."""
    h = hashlib.sha256(upload_fingerprint(state).encode())
    h.update(site.model_dump_json().encode())
    for p in [*site.bim, site.config, site.correspondences]:
        if p is None:
            continue
        try:
            st = Path(p).stat()
            h.update(f"{p}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
        except OSError:
            h.update(f"{p}\0missing\n".encode())
    h.update(__version__.encode())
    return h.hexdigest()
