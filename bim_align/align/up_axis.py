"""Up directions of both sides of the alignment, and how each was decided.

BIM: an IFC is Z-up; a mesh file's up axis is declared (``bim.up_axis``, a synthetic survey's
``site.json``, glTF's Y-up) or unknown, and then it is inferred from the geometry: a building's
area-weighted face normals are dominated by horizontal slabs and roofs and by vertical walls, so
the up axis is the one whose horizontal faces (normals within ``horizontal_tol_deg`` of it) have the
largest area. Axes along which the model is thin (a facade-only BIM is thin along its normal) are
not candidates. The sign is settled only by geometric evidence, else both signs stay hypotheses:
an open mesh by more area facing one way (roofs and slab tops are modelled, seldom their
undersides), a closed one by being bottom-heavy (the ground slab and the lower storeys cover more
plan area than the top: setbacks, cores and unfinished storeys). The rule "largest horizontal area"
assumes floors and roofs: a single-storey box whose long wall outweighs its roof is read sideways
(both axes are kept when they are within ``axis_ratio``), and the photo verification decides.

As-built: the ground plane's normal (oriented to the cameras) and the cameras' gravity (UAV photos
are taken with the horizon level: every image-right axis is horizontal, so up is the direction most
perpendicular to them, signed by the mean image-up; the mean image-up alone leans with the pitch
when the cameras do not surround the building); both are recorded with the angle between them, and
they must agree within ``max_disagreement_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bim_align.align.sampling import face_areas_normals, sample_surface
from bim_align.geometry import camera_gravity
from bim_align.io.bim import axis_vector, normalize_axis

AXES = ("x", "y", "z")


@dataclass
class BimUp:
    """The BIM's up direction hypotheses (unit vectors in the BIM frame), most likely first."""

    hypotheses: list[np.ndarray]
    axis: str | None
    """'z', '-y', ... when one direction is known; 'y?' when the axis is known but not its sign; None."""
    method: str
    """How it was decided: 'declared (...)' or 'geometry (...)'."""
    sign_settled: bool
    """True when declared or when the geometry settled the sign (then ``hypotheses`` has one entry)."""
    evidence: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "axis": self.axis,
            "method": self.method,
            "sign_settled": self.sign_settled,
            "hypotheses": [[float(x) for x in h] for h in self.hypotheses],
            **self.evidence,
        }


@dataclass
class AsBuiltUp:
    """The reconstruction's up direction (SfM frame) from the ground plane and from the cameras."""

    up: np.ndarray | None
    source: str
    """'ground_plane+cameras', 'ground_plane', 'cameras', or why there is none."""
    ground: np.ndarray | None = None
    cameras: np.ndarray | None = None
    angle_deg: float | None = None
    """Angle between the ground normal and the camera up, when both exist."""
    agree: bool | None = None
    camera_consistency: float | None = None
    """Length of the mean image-up vector (1: every photo level; near 0: no usable gravity)."""

    @property
    def trusted(self) -> bool:
        """Measured and not contradicted: good enough to constrain the rotation."""
        return self.up is not None and self.agree is not False

    def to_json(self) -> dict[str, Any]:
        def vec(v: np.ndarray | None) -> list[float] | None:
            return None if v is None else [float(x) for x in v]

        return {
            "up": vec(self.up),
            "source": self.source,
            "ground": vec(self.ground),
            "cameras": vec(self.cameras),
            "angle_deg": self.angle_deg,
            "agree": self.agree,
            "camera_consistency": self.camera_consistency,
            "trusted": self.trusted,
        }


def _axis_name(k: int, sign: float) -> str:
    return ("-" if sign < 0 else "") + AXES[k]


def infer_bim_up(
    vertices: np.ndarray,
    faces: np.ndarray,
    declared: str | None = None,
    declared_by: str = "bim.up_axis",
    horizontal_tol_deg: float = 10.0,
    min_extent_fraction: float = 0.1,
    axis_ratio: float = 1.5,
    sign_margin: float = 0.2,
) -> BimUp:
    """The BIM's up hypotheses: the declared axis, else the geometry's (see the module docstring).

    ``axis_ratio``: the best axis' horizontal area must exceed the runner-up's by this factor, else
    both axes stay hypotheses. ``sign_margin``: a sign cue must lean at least this much (a relative
    difference) to settle the sign.
    """
    if declared:
        # The declared axis holds; the geometry's evidence (a facade's thin axis) still serves the search.
        shape = infer_bim_up(
            vertices,
            faces,
            None,
            declared_by,
            horizontal_tol_deg,
            min_extent_fraction,
            axis_ratio,
            sign_margin,
        )
        facing = str(shape.evidence.get("surface_facing", ""))[-1:]
        evidence = {k: v for k, v in shape.evidence.items() if k in ("horizontal_area_fraction", "thin_axes")}
        a = normalize_axis(declared)
        if facing and facing != a[-1]:  # a one-sided surface whose facing axis is not up: a facade
            evidence["thin_axes"] = sorted(set(evidence["thin_axes"]) | {facing})
        evidence["thin_axes"] = [t for t in evidence["thin_axes"] if t != a[-1]]
        return BimUp([axis_vector(declared)], a, f"declared ({declared_by})", True, evidence)
    V = np.asarray(vertices, np.float64)
    areas, normals = face_areas_normals(V, faces)
    cos_h = np.cos(np.radians(horizontal_tol_deg))
    ext = np.ptp(V, axis=0)
    h_area = np.array([areas[np.abs(normals[:, k]) >= cos_h].sum() for k in range(3)])
    allowed = ext >= min_extent_fraction * max(float(ext.max()), 1e-12)
    order = [int(k) for k in np.argsort(-np.where(allowed, h_area, -1.0)) if allowed[k]]
    best = order[0]
    second = order[1] if len(order) > 1 else None
    evidence: dict[str, Any] = {
        "horizontal_area_fraction": {AXES[k]: float(h_area[k] / max(areas.sum(), 1e-300)) for k in range(3)},
        "thin_axes": [AXES[k] for k in range(3) if not allowed[k]],
    }
    axes = [best]
    if second is not None and h_area[best] < axis_ratio * h_area[second]:
        axes.append(second)  # no clear winner: both axes stay hypotheses
    cues = _sign_cues(V, faces, areas, normals, best, cos_h)
    evidence["sign_cues"] = cues
    # An open mesh (more area facing one way) is judged by that alone: without its underside the
    # bottom band's plan coverage is just wall edges. A closed one by its plan coverage.
    why = "facing_area" if abs(cues["facing_area"]) >= sign_margin else "bottom_heavy"
    lean = cues.get(why, 0.0)
    others = [h_area[k] for k in range(3) if k != best]
    if abs(cues["facing_area"]) >= 0.5 and max(others) < 0.15 * h_area[best]:
        # A one-sided surface and little else (a 2.5D mesh): a roof or terrain seen from above, or a
        # facade seen from the front. Up is its facing axis or one in its plane; the photos decide.
        face = _axis_name(best, float(np.sign(cues["facing_area"])))
        inplane = [k for k in range(3) if k != best]
        hyps = [axis_vector(face)] + [axis_vector(_axis_name(k, sg)) for k in inplane for sg in (1.0, -1.0)]
        evidence["surface_facing"] = face
        evidence["thin_axes"] = sorted(set(evidence["thin_axes"]) | {AXES[best]})
        return BimUp(
            hyps,
            face + "?",
            f"geometry (a one-sided surface facing {face}: up is {face} or in its plane; all kept)",
            False,
            evidence,
        )
    settled = len(axes) == 1 and abs(lean) >= sign_margin
    if settled:
        name = _axis_name(best, float(np.sign(lean)))
        return BimUp(
            [axis_vector(name)],
            name,
            f"geometry (largest horizontal area on {AXES[best]}; sign: {why})",
            True,
            evidence,
        )
    hyps = []
    for k in axes:
        s = (1.0 if lean >= 0 else -1.0) if k == best else 1.0  # the sign the cue leans to comes first
        hyps += [axis_vector(_axis_name(k, s)), axis_vector(_axis_name(k, -s))]
    label = AXES[best] + "?"
    method = f"geometry (largest horizontal area on {AXES[best]}; sign unsettled, both kept" + (
        f"; {AXES[axes[1]]} nearly as large, kept too)" if len(axes) > 1 else ")"
    )
    return BimUp(hyps, label, method, False, evidence)


def _sign_cues(
    V: np.ndarray, faces: np.ndarray, areas: np.ndarray, normals: np.ndarray, k: int, cos_h: float
) -> dict[str, float]:
    """Signed cues in [-1, 1] for +axis ``k`` being up (positive) or down (negative)."""
    up = areas[normals[:, k] >= cos_h].sum()
    down = areas[normals[:, k] <= -cos_h].sum()
    cues = {"facing_area": float((up - down) / max(up + down, 1e-300))}
    # Plan area covered near the bottom vs near the top (an occupancy raster of the face centroids,
    # area-weighted by sampling): the ground slab and lower storeys are wider than the top.
    P, _, _ = sample_surface(V, faces, 20000, seed=0)
    h = P[:, k]
    lo, hi = np.percentile(h, 1), np.percentile(h, 99)
    if hi - lo <= 0:
        return cues
    plan = np.delete(P, k, axis=1)
    cell = float(np.ptp(plan, axis=0).max()) / 48.0 or 1.0
    keys = np.floor((plan - plan.min(0)) / cell).astype(np.int64)

    def covered(sel: np.ndarray) -> int:
        return len(np.unique(keys[sel], axis=0)) if sel.any() else 0

    band = 0.15 * (hi - lo)
    bottom, top = covered(h <= lo + band), covered(h >= hi - band)
    if bottom + top > 0:
        cues["bottom_heavy"] = float((bottom - top) / (bottom + top))
    return cues


def asbuilt_up(
    rotations: np.ndarray,
    ground_plane: list[float] | np.ndarray | None,
    max_disagreement_deg: float = 15.0,
    min_camera_consistency: float = 0.5,
) -> AsBuiltUp:
    """The reconstruction's up from the ground plane (a, b, c, d; normal towards the cameras) and the
    cameras (``rotations`` [N,3,3] world -> camera). Prefers the ground normal when the two agree."""
    ground = None
    if ground_plane is not None:
        n = np.asarray(ground_plane, np.float64)[:3]
        if np.linalg.norm(n) > 0:
            ground = n / np.linalg.norm(n)
    R = np.asarray(rotations, np.float64).reshape(-1, 3, 3)
    cams, _, consistency = camera_gravity(R, min_camera_consistency)
    if ground is not None and cams is not None:
        angle = float(np.degrees(np.arccos(np.clip(ground @ cams, -1.0, 1.0))))
        agree = angle <= max_disagreement_deg
        return AsBuiltUp(ground, "ground_plane+cameras", ground, cams, angle, agree, consistency)
    if ground is not None:
        return AsBuiltUp(ground, "ground_plane", ground, None, None, None, consistency)
    if cams is not None:
        return AsBuiltUp(cams, "cameras", None, cams, None, None, consistency)
    why = (
        "no ground plane, and the cameras' image-up directions do not agree"
        if len(R)
        else "no ground plane and no cameras"
    )
    return AsBuiltUp(None, why, None, None, None, None, consistency)
