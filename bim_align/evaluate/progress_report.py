"""The report's progress section: what is built, what is not, what deviates (issue 17).

Reads ``progress/elements.json`` (the progress stage's records) and the run's BIM (``bim/mesh.npz``
with ``bim/elements.json``); adds counts per status and per storey, a plan view and two oblique
views of the BIM coloured by status, a deviation heat map on the built elements, the list of
``not_built`` / ``deviating`` elements and, when ``progress/elements.glb`` exists, an interactive
3D view of it with the vendored ``<model-viewer>`` (offline; see ``vendor/README.md``).
"""

from __future__ import annotations

import base64
import hashlib
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from bim_align.evaluate.plots import _png
from bim_align.evaluate.report_doc import Doc
from bim_align.progress.records import read_elements_json, status_counts
from bim_align.progress.status import NO_RECORD_COLOR, STATUS_COLORS, STATUSES, ElementProgress, status_rgb
from bim_align.progress.views import OBLIQUES, PLAN, View, ViewImage, colour_image, render_faces
from bim_align.run_folder import RunFolder, atomic_file

PROGRESS_PLOTS = (
    "progress_plan.png",
    "progress_oblique_sw.png",
    "progress_oblique_ne.png",
    "progress_deviation.png",
)
"""The pictures this section writes into ``report_files/``."""
VIEWER_JS = "model-viewer-umd.min.js"
VIEWER_SHA256 = "d785423b1d046ea84a9f59ef6cf15f3077603e1bf938b01ced9b0240691884a2"
"""@google/model-viewer 4.4.0, dist/model-viewer-umd.min.js (three.js bundled)."""
VENDOR_DIR = Path(__file__).with_name("vendor")
EMBED_GLB_MAX_BYTES = 40 * 2**20
"""A larger elements.glb is linked, not embedded (a browser opens it over http only)."""
VIEW_WIDTH_PX = 640
LISTED_MAX = 200
"""Rows of the not_built / deviating list at most (the CSV has them all)."""


@dataclass
class BimFaces:
    vertices: np.ndarray
    faces: np.ndarray
    face_element: np.ndarray
    element_ids: list[str]
    up_axis: str | list[float] | None
    """The BIM's up: an axis name or a vector in BIM axes (the progress stage's ``bim_up``)."""
    units: str | None


def read_run_bim(run: RunFolder) -> BimFaces | None:
    """The BIM the run loaded (``bim/mesh.npz``, ``bim/elements.json``), or None when absent or unreadable."""
    npz, el = run.root / "bim" / "mesh.npz", run.root / "bim" / "elements.json"
    if not npz.is_file() or not el.is_file():
        return None
    try:
        d = np.load(npz)
        info = json.loads(el.read_text())
        return BimFaces(
            np.asarray(d["vertices"], np.float64),
            np.asarray(d["faces"], np.int64),
            np.asarray(d["face_element"], np.int64),
            [str(i) for i in info["ids"]],
            info.get("up_axis"),
            info.get("units"),
        )
    except (OSError, ValueError, KeyError):
        return None


def storey_rows(records: Sequence[ElementProgress]) -> list[list[Any]]:
    """Per storey (in order of appearance; ``-`` for none): the count of each status and the total."""
    by: dict[str, dict[str, int]] = {}
    for r in records:
        by.setdefault(r.storey or "-", dict.fromkeys(STATUSES, 0))[r.status] += 1
    return [[s, *(c[k] for k in STATUSES), sum(c.values())] for s, c in by.items()]


REASON_WORDS: dict[str, str] = {
    "unseen": "unseen (too little of them in view)",
    "no_evidence": "without evidence (holes of the dense cloud: neither points on them nor enough seen through)",
    "indistinct": "indistinct (within the tolerance of other elements)",
    "thin": "too thin for the survey's resolution (fly lower or take larger photos)",
}
"""How the report words each ``reason`` of a not_visible record."""


def reason_counts(records: list[ElementProgress]) -> dict[str, int]:
    """The not_visible records per ``reason``, in the order of ``REASON_WORDS`` (unknown reasons last)."""
    n: dict[str, int] = {}
    for r in records:
        if r.status == "not_visible" and r.reason:
            n[r.reason] = n.get(r.reason, 0) + 1
    order = list(REASON_WORDS)
    return dict(sorted(n.items(), key=lambda kv: order.index(kv[0]) if kv[0] in order else len(order)))


def face_status_rgb(bim: BimFaces, status_of: dict[str, str]) -> np.ndarray:
    """[F,3] RGB (0-1) of each face: its element's status colour."""
    el_rgb = np.array([status_rgb(status_of.get(i)) for i in bim.element_ids]).reshape(-1, 3)
    return el_rgb[bim.face_element]


def deviation_scale(records: Sequence[ElementProgress], tolerance: float | None) -> float:
    """Top of the heat map's colour scale: twice the tolerance, or the largest offset when larger."""
    offs = [
        r.deviation_cm.offset
        for r in records
        if r.status in ("built", "deviating") and r.deviation_cm.offset is not None
    ]
    top = max(offs, default=0.0)
    return float(max(2.0 * (tolerance or 0.0), top, 1e-6))


def face_deviation_rgb(
    bim: BimFaces, records: Sequence[ElementProgress], vmax: float, cmap: str = "plasma"
) -> np.ndarray:
    """[F,3] RGB: built and deviating elements by their fitted offset (0..vmax), the rest light grey."""
    grey = status_rgb(None)
    off = {
        r.id: r.deviation_cm.offset
        for r in records
        if r.status in ("built", "deviating") and r.deviation_cm.offset is not None
    }
    cm = colormaps[cmap]
    el = np.array([cm(min(off[i] / vmax, 1.0))[:3] if i in off else grey for i in bim.element_ids]).reshape(
        -1, 3
    )
    return el[bim.face_element]


def _view_figure(
    rgb: np.ndarray, title: str, handles: list | None = None, mappable: Any = None, label: str = ""
) -> bytes:
    h, w = rgb.shape[:2]
    fig = Figure(figsize=(7.2, 0.6 + 7.2 * h / w * 0.86))
    ax = fig.add_axes((0.01, 0.01, 0.84 if mappable is not None else 0.98, 0.9))
    ax.imshow(rgb, interpolation="nearest")
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)
    if handles:
        ax.legend(handles=handles, loc="lower left", fontsize=7, framealpha=0.85)
    if mappable is not None:
        cax = fig.add_axes((0.87, 0.1, 0.03, 0.75))
        fig.colorbar(mappable, cax=cax, label=label)
    return _png(fig)


def progress_figures(
    bim: BimFaces,
    records: Sequence[ElementProgress],
    tolerance: float | None,
    unit: str = "cm",
    width: int = VIEW_WIDTH_PX,
) -> dict[str, bytes]:
    """The section's PNGs by file name (``PROGRESS_PLOTS``): three status views and the heat map."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    from bim_align.progress.visibility import ElementRaycaster

    status_of = {r.id: r.status for r in records}
    counts = status_counts(records)
    handles = [Patch(color=STATUS_COLORS[s], label=f"{s} ({counts[s]})") for s in STATUSES if counts[s]]
    if any(i not in status_of for i in bim.element_ids):
        handles.append(Patch(color=NO_RECORD_COLOR, label="no record"))
    caster = ElementRaycaster(bim.vertices, bim.faces)
    rgb = face_status_rgb(bim, status_of)
    out: dict[str, bytes] = {}
    shots: dict[str, ViewImage] = {}
    views: tuple[View, ...] = (PLAN, *OBLIQUES)
    titles = {
        "plan": "Plan view (from above)",
        "oblique_sw": "Oblique view from the south-west",
        "oblique_ne": "Oblique view from the north-east",
    }
    for v in views:
        shots[v.name] = render_faces(bim.vertices, bim.faces, v, bim.up_axis, width, caster)
        out[f"progress_{v.name}.png"] = _view_figure(
            colour_image(shots[v.name], rgb, bim.face_element),
            f"{titles[v.name]}, coloured by status",
            handles,
        )
    vmax = deviation_scale(records, tolerance)
    heat = colour_image(shots["oblique_sw"], face_deviation_rgb(bim, records, vmax), bim.face_element)
    sm = ScalarMappable(Normalize(0.0, vmax), colormaps["plasma"])
    out["progress_deviation.png"] = _view_figure(
        heat, "Fitted offset of built and deviating elements (others grey)", None, sm, f"offset ({unit})"
    )
    return out


def copy_viewer(files_dir: Path) -> Path:
    """The vendored viewer script in ``report_files/`` (copied when missing or different), checked."""
    src = VENDOR_DIR / VIEWER_JS
    data = src.read_bytes()
    if hashlib.sha256(data).hexdigest() != VIEWER_SHA256:
        raise ValueError(
            f"{src} does not hold the pinned model-viewer build (sha256 differs): "
            "reinstall the package or restore the file (see vendor/README.md)"
        )
    dst = files_dir / VIEWER_JS
    if not dst.is_file() or dst.read_bytes() != data:
        with atomic_file(dst) as tmp:
            shutil.copyfile(src, tmp)
    return dst


def glb_source(glb: Path, rel: str) -> str:
    """A data URI of the GLB when small enough (a ``file://`` page may not fetch files), else ``rel``."""
    if glb.stat().st_size > EMBED_GLB_MAX_BYTES:
        return rel
    return "data:model/gltf-binary;base64," + base64.b64encode(glb.read_bytes()).decode()


def _element_label(r: ElementProgress) -> str:
    return r.name or r.id


def add_progress_section(doc: Doc, run: RunFolder, files_dir: Path, figure: Any) -> dict[str, Any]:
    """Append the progress section to ``doc``; ``figure(doc, name, png, caption)`` writes and adds a plot.

    Returns a summary (``counts``, ``pictures``, ``viewer``, ``notes``) for the report's artifact.
    """
    doc.h(2, "Progress: what is built")
    path = run.progress_dir / "elements.json"
    if not path.is_file():
        doc.p(
            "No per-element progress: `progress/elements.json` is missing (the progress stage did not run)."
        )
        return {"counts": None, "pictures": [], "viewer": False, "notes": ["progress/elements.json missing"]}
    try:
        records, meta = read_elements_json(path)
    except (OSError, ValueError, KeyError) as e:
        doc.p(f"`progress/elements.json` is unreadable ({e}): re-run the progress stage.")
        return {
            "counts": None,
            "pictures": [],
            "viewer": False,
            "notes": [f"progress/elements.json unreadable: {e}"],
        }
    counts = status_counts(records)
    tol = (meta.get("tolerances") or {}) if isinstance(meta.get("tolerances"), dict) else {}
    unit = (
        (meta.get("units") or {}).get("deviation") if isinstance(meta.get("units"), dict) else None
    ) or "cm"
    date = meta.get("survey_date")
    conf = meta.get("alignment_confidence") if isinstance(meta.get("alignment_confidence"), dict) else {}
    if conf.get("statuses_provisional"):
        why = "; ".join(conf.get("reasons") or []) or "no confidence recorded"
        doc.p(
            f"**Provisional: the alignment's confidence is {conf.get('level', 'unknown')} ({why}).** "
            "Every status below was measured under that alignment; check the alignment before acting on them."
        )
    doc.p(
        f"{len(records)} BIM elements" + (f", survey of {date}" if date else "") + ". "
        "Status per element under the final alignment ([elements.csv](progress/elements.csv), "
        "[elements.json](progress/elements.json)"
        + (", [progress.ifc](progress/progress.ifc)" if (run.progress_dir / "progress.ifc").is_file() else "")
        + ")."
    )
    doc.table(
        ["status", "elements", "share"],
        [[s, counts[s], f"{100.0 * counts[s] / max(len(records), 1):.1f} %"] for s in STATUSES],
    )
    why = reason_counts(records)
    if why:
        doc.p(
            "Why elements got no verdict: "
            + ", ".join(f"{n} {REASON_WORDS.get(r, r)}" for r, n in why.items())
            + "."
        )
    rows = storey_rows(records)
    if len(rows) > 1 or (rows and rows[0][0] != "-"):
        doc.table(["storey", *STATUSES, "total"], rows)
    notes: list[str] = []
    pictures: list[str] = []
    bim = read_run_bim(run)
    if bim is None:
        doc.p("No BIM mesh in `bim/` (mesh.npz, elements.json): no pictures of the progress.")
        notes.append("bim/mesh.npz missing: no progress pictures")
    elif len(bim.face_element) != len(bim.faces) or (
        len(bim.face_element) and bim.face_element.max() >= len(bim.element_ids)
    ):
        doc.p(
            "`bim/elements.json` does not match `bim/mesh.npz`: no pictures of the progress (re-run load-bim)."
        )
        notes.append("bim/ inconsistent: no progress pictures")
    else:
        if isinstance(meta.get("bim_up"), list) and len(meta["bim_up"]) == 3:
            bim.up_axis = [float(x) for x in meta["bim_up"]]
        tol_dev = tol.get("deviation") if isinstance(tol.get("deviation"), (int, float)) else None
        captions = {
            "progress_plan.png": "Plan view of the BIM coloured by status",
            "progress_oblique_sw.png": "Oblique view (south-west) coloured by status",
            "progress_oblique_ne.png": "Oblique view (north-east) coloured by status",
            "progress_deviation.png": f"Deviation heat map: fitted offset of the built elements ({unit})",
        }
        for name, png in progress_figures(bim, records, tol_dev, unit).items():
            figure(doc, name, png, captions[name])
            pictures.append(name)
    glb = run.progress_dir / "elements.glb"
    viewer = False
    if glb.is_file():
        try:
            script = copy_viewer(files_dir)
            doc.viewer(
                glb_source(glb, "progress/elements.glb"),
                str(script.relative_to(run.root)),
                "progress/elements.glb",
                "The BIM coloured by status with the as-built points (drag to turn, scroll to zoom)",
            )
            viewer = True
        except (OSError, ValueError) as e:
            doc.p(f"No 3D view: {e}")
            notes.append(f"3D viewer: {e}")
    listed = [r for r in records if r.status in ("not_built", "deviating")]
    if listed:
        doc.h(3, f"Not built or deviating ({len(listed)})")
        listed.sort(key=lambda r: (r.status, r.storey or "", _element_label(r)))
        doc.table(
            [
                "element",
                "id",
                "class",
                "storey",
                "status",
                "visible",
                "supported",
                f"offset ({unit})",
                f"median distance ({unit})",
            ],
            [
                [
                    _element_label(r),
                    r.id,
                    r.ifc_class,
                    r.storey,
                    r.status,
                    r.visible_fraction,
                    r.supported_fraction,
                    r.deviation_cm.offset,
                    r.deviation_cm.median,
                ]
                for r in listed[:LISTED_MAX]
            ],
        )
        if len(listed) > LISTED_MAX:
            doc.p(f"... and {len(listed) - LISTED_MAX} more in `progress/elements.csv`.")
    else:
        doc.p("No element is not_built or deviating.")
    return {"counts": counts, "pictures": pictures, "viewer": viewer, "notes": notes}
