"""A hand-made run folder with per-element progress, for the progress report and viewer tests.

No test functions here: ``make_progress_run`` writes ``bim/`` (five boxes in mm, Z-up, with their
element ids, classes and storeys), ``progress/elements.json`` with known statuses and
``progress/elements.glb``; nothing of the pipeline runs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import trimesh

from bim_align.progress.glb import elements_scene, write_elements_glb
from bim_align.progress.records import write_elements_json
from bim_align.progress.status import Deviation, ElementProgress
from bim_align.run_folder import RunFolder

# name: (centre mm, size mm, class, storey, status, offset cm)
ELEMENTS = {
    "Slab": ((0, 0, -150), (12000, 8000, 300), "IfcSlab", "Level 0", "built", 0.4),
    "C1": ((-4000, -2000, 1500), (400, 400, 3000), "IfcColumn", "Level 0", "built", 0.6),
    "C2": ((4000, -2000, 1500), (400, 400, 3000), "IfcColumn", "Level 0", "not_built", None),
    "W1": ((0, 3000, 1500), (8000, 200, 3000), "IfcWall", "Level 1", "deviating", 4.2),
    "B1": ((0, -3000, 2800), (200, 200, 200), "IfcBeam", "Level 1", "not_visible", None),
}
IDS = {name: f"GUID{k:02d}" for k, name in enumerate(ELEMENTS)}


def element_meshes() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices mm, faces, face_element) of the five boxes, in ``ELEMENTS`` order."""
    V, F, fe = [], [], []
    n = 0
    for k, (c, size, *_rest) in enumerate(ELEMENTS.values()):
        b = trimesh.creation.box(size, transform=trimesh.transformations.translation_matrix(c))
        V.append(b.vertices)
        F.append(b.faces + n)
        fe.append(np.full(len(b.faces), k))
        n += len(b.vertices)
    return np.concatenate(V), np.concatenate(F), np.concatenate(fe)


def records() -> list[ElementProgress]:
    out = []
    for name, (_c, _s, cls, storey, status, off) in ELEMENTS.items():
        seen = status != "not_visible"
        out.append(
            ElementProgress(
                id=IDS[name],
                name=name,
                ifc_class=cls,
                storey=storey,
                status=status,
                visible_fraction=0.8 if seen else 0.0,
                supported_fraction=0.05 if status == "not_built" else (0.9 if seen else 0.0),
                deviation_cm=Deviation(
                    median=None if off is None else off / 2,
                    p95=None if off is None else off * 1.5,
                    offset=off,
                ),
                n_points=0 if off is None else 120,
                n_samples=200,
            )
        )
    return out


def make_progress_run(root: Path, n_points: int = 3000) -> RunFolder:
    run = RunFolder(root / "run")
    V, F, fe = element_meshes()
    bim = run.root / "bim"
    bim.mkdir(parents=True)
    np.savez_compressed(bim / "mesh.npz", vertices=V, faces=F, face_element=fe.astype(np.int32))
    ids = list(IDS.values())
    (bim / "elements.json").write_text(
        json.dumps(
            {
                "ids": ids,
                "classes": [e[2] for e in ELEMENTS.values()],
                "face_element": fe.tolist(),
                "units": "mm",
                "alpha_cm_per_bim_unit": 0.1,
                "sources": [],
                "up_axis": "z",
            }
        )
    )
    trimesh.Trimesh(V, F, process=False).export(str(bim / "bim.ply"))
    run.progress_dir.mkdir(parents=True)
    recs = records()
    write_elements_json(
        run.progress_dir / "elements.json",
        recs,
        {
            "survey_date": "2026-05-04",
            "units": {"bim": "mm", "alpha_cm_per_bim_unit": 0.1, "deviation": "cm"},
            "tolerances": {"unit": "cm", "deviation": 3.0},
        },
    )
    # As-built points on the tops of the built elements.
    rng = np.random.default_rng(0)
    pts = np.stack(
        [rng.uniform(-6000, 6000, n_points), rng.uniform(-4000, 4000, n_points), np.zeros(n_points)], 1
    )
    write_elements_glb(
        run.progress_dir / "elements.glb",
        elements_scene(
            V,
            F,
            fe,
            ids,
            {r.id: r.status for r in recs},
            pts,
            np.full((n_points, 3), 90, np.uint8),
            m_per_unit=1e-3,
            up_axis="z",
            max_points=n_points // 2,
        ),
    )
    return run
