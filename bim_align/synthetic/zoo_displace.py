"""Displaced-element truth for the site zoo (opt-in): a few built elements stand 1-5 cm off the BIM.

The rendered as-built moves, the BIM does not. Each displaced element's as-built placement keeps its
small tilt but its centre moves by exactly the drawn displacement (replacing its background rigid
deviation), so the truth is the vector itself. The direction is the element's dominant face normal
(a wall out of line, a column off its grid point): a shift within a face's own plane would be
invisible to any geometric survey. Its own random stream: the rest of the site is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bim_align.synthetic.zoo_building import IFC_WINDOW, ZooBuilding

DISPLACE_RANGE_CM: tuple[float, float] = (1.0, 5.0)
"""Magnitudes drawn uniformly in this range (issue 17: 'a few displaced by 1-5 cm')."""


@dataclass(frozen=True)
class Displacement:
    index: int
    """Element index in ``ZooBuilding.elements``."""
    vector_m: np.ndarray
    """[3] displacement of the element's centre, design frame (Z-up, metres)."""

    @property
    def magnitude_cm(self) -> float:
        return float(np.linalg.norm(self.vector_m) * 100.0)


def dominant_normal(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit axis of the largest area-weighted normal direction of a mesh (sign arbitrary)."""
    t = vertices[faces]
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])  # length = 2 x area: area-weighted
    area = np.linalg.norm(n, axis=1)
    u = n / np.maximum(area, 1e-300)[:, None]
    _, V = np.linalg.eigh((u * area[:, None]).T @ u)
    return V[:, -1]


def displacement_candidates(zb: ZooBuilding) -> list[int]:
    """Built BIM elements a drone survey can see: facade elements first, else every standing one.

    Windows are left out: one sits in its wall's opening, a few cm behind the wall's face, so the
    as-built points there belong to the wall and no survey measures the window apart (measured on
    tuning zoo 0: both displaced windows had no points of their own).
    """
    standing = [
        k for k, e in enumerate(zb.elements) if e.in_bim and e.in_scene and e.element.ifc_class != IFC_WINDOW
    ]
    facade = [k for k in standing if zb.elements[k].side is not None]
    return facade or standing


def draw_displacements(
    rng: np.random.Generator, zb: ZooBuilding, n: int, range_cm: tuple[float, float] = DISPLACE_RANGE_CM
) -> list[Displacement]:
    """``n`` distinct candidate elements (fewer when fewer exist), each with its displacement."""
    cand = displacement_candidates(zb)
    picks = rng.choice(len(cand), size=min(n, len(cand)), replace=False) if n > 0 and cand else []
    out = []
    for p in sorted(int(i) for i in picks):
        k = cand[p]
        e = zb.elements[k].element
        mag = float(rng.uniform(*range_cm)) / 100.0
        sign = 1.0 if rng.random() < 0.5 else -1.0
        out.append(Displacement(k, sign * mag * dominant_normal(e.vertices, e.faces)))
    return out


def apply_displacements(T: np.ndarray, zb: ZooBuilding, moves: list[Displacement]) -> np.ndarray:
    """Copy of the [E,4,4] as-built deviations with each displaced element's centre moved by its vector."""
    out = np.array(T, dtype=np.float64, copy=True)
    for d in moves:
        c = zb.elements[d.index].element.vertices.mean(axis=0)
        R = out[d.index][:3, :3]
        out[d.index][:3, 3] = c - R @ c + d.vector_m
    return out


def displaced_json(zb: ZooBuilding, moves: list[Displacement]) -> dict[str, dict]:
    """``site.json``'s ``bim_displaced``: element id -> vector (cm, design frame) and magnitude (cm)."""
    return {
        zb.elements[d.index].element.id: {
            "vector_cm": [round(float(x) * 100.0, 4) for x in d.vector_m],
            "magnitude_cm": round(d.magnitude_cm, 4),
            "frame": "design (Z-up, metres x 100)",
        }
        for d in moves
    }
