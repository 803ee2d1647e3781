"""Temporary works of the site zoo, in the photos but never in the BIM.

Scaffold along a facade (thin open tubes, boards on some lifts), a lattice tower crane beside or
over the building, containers and site huts standing against it. All are added to a
``SceneBuilder`` in the design frame (metres, Z-up) and reserve their ground in a ``Placer`` so the
free-standing clutter drawn later keeps off them.
"""

from __future__ import annotations

import numpy as np

from bim_align.synthetic.building import beam_mesh, box_mesh
from bim_align.synthetic.site import Placer, SceneBuilder, axis_rotation
from bim_align.synthetic.zoo_building import Run

_Z = np.array([0.0, 0.0, 1.0])


def _bar(B: SceneBuilder, p0, p1, w: float, label: str, tint, material: str) -> None:
    v, f = beam_mesh(np.asarray(p0, float), np.asarray(p1, float), w)
    B.add(v, f, label, tint, material)


def _pt(run: Run, a: float, off: float, z: float) -> np.ndarray:
    return np.r_[run.point(a, off), z]


def scaffold(B: SceneBuilder, rng: np.random.Generator, run: Run, top_z: float, pl: Placer) -> dict:
    """Tube-and-fitting scaffold along ``run`` up to just above ``top_z`` (2 m lifts, 2.4 m bays)."""
    tube = 0.06
    inner, outer = 0.6, 1.65
    a0, a1 = run.a0 - 0.8, run.a1 + 0.8
    n_bays = max(1, int(np.ceil((a1 - a0) / 2.4)))
    a = np.linspace(a0, a1, n_bays + 1)
    lifts = np.arange(2.0, top_z + 1e-6, 2.0)
    if len(lifts) == 0 or lifts[-1] < top_z - 0.5:
        lifts = np.r_[lifts, lifts[-1] + 2.0 if len(lifts) else 2.0]
    H = float(lifts[-1] + 1.1)
    tint = rng.uniform(0.9, 1.1, 3)
    for off in (inner, outer):
        for ai in a:
            _bar(B, _pt(run, ai, off, 0.0), _pt(run, ai, off, H), tube, "scaffold", tint, "scaffold")
    boards = 0
    for z in lifts:
        for off in (inner, outer):
            _bar(B, _pt(run, a0, off, z), _pt(run, a1, off, z), tube, "scaffold", tint, "scaffold")
        for ai in a:
            _bar(
                B,
                _pt(run, ai, inner - 0.15, z + 0.06),
                _pt(run, ai, outer + 0.15, z + 0.06),
                tube,
                "scaffold",
                tint,
                "scaffold",
            )
        for dz in (0.5, 1.0):  # guard rails on the outer side
            _bar(
                B,
                _pt(run, a0, outer, z + dz),
                _pt(run, a1, outer, z + dz),
                tube,
                "scaffold",
                tint,
                "scaffold",
            )
        if rng.random() < 0.75:  # boarded lift, with a toe board
            p, q = _pt(run, a0, inner + 0.05, z + 0.09), _pt(run, a1, outer - 0.05, z + 0.14)
            B.box(
                np.minimum(p, q), np.maximum(p, q), "scaffold", rng.uniform(0.85, 1.15, 3), material="timber"
            )
            p, q = _pt(run, a0, outer - 0.05, z + 0.14), _pt(run, a1, outer - 0.08, z + 0.3)
            B.box(
                np.minimum(p, q), np.maximum(p, q), "scaffold", rng.uniform(0.85, 1.15, 3), material="timber"
            )
            boards += 1
    # Facade braces: zig-zag on the outer face every few bays.
    zs = np.r_[0.0, lifts]
    for k in range(0, n_bays, 4):
        for m in range(len(zs) - 1):
            lo_a, hi_a = (a[k], a[k + 1]) if m % 2 == 0 else (a[k + 1], a[k])
            _bar(
                B,
                _pt(run, lo_a, outer + 0.08, zs[m]),
                _pt(run, hi_a, outer + 0.08, zs[m + 1]),
                tube,
                "scaffold",
                tint,
                "scaffold",
            )
    for ai in np.arange(a0, a1 + 1e-6, 2.0):
        x, y = run.point(ai, 0.5 * (inner + outer))
        pl.claim(x, y, 1.2)
    return {
        "side": run.side,
        "extent_m": [float(a0), float(a1)],
        "height_m": H,
        "lifts": len(lifts),
        "boarded_lifts": boards,
    }


def lattice_crane(
    B: SceneBuilder,
    rng: np.random.Generator,
    base_xy: np.ndarray,
    H: float,
    yaw: float,
    jib_len: float,
    counter_len: float,
    pl: Placer,
    clear_z: float,
) -> dict:
    """A lattice tower crane: mast, slewing unit and cab, apex, triangular jib, counter-jib, ties, hook.

    The hook hangs above ``clear_z`` (the building's planned top), so it never enters the building.
    """
    Rz = axis_rotation(_Z, yaw)
    c = np.r_[np.asarray(base_xy, float), 0.0]
    P = lambda x, y, z: c + Rz @ np.array([x, y, z], float)
    tint = rng.uniform(0.9, 1.1, 3)
    chord, lace = 0.16, 0.08
    a = 0.8  # half the mast section
    B.box(c + np.array([-2.2, -2.2, 0.0]), c + np.array([2.2, 2.2, 0.8]), "crane", (0.55, 0.55, 0.55))
    corners = [(-a, -a), (a, -a), (a, a), (-a, a)]
    for x, y in corners:
        _bar(B, P(x, y, 0.8), P(x, y, H), chord, "crane", tint, "crane")
    n_sec = max(2, round((H - 0.8) / 2.0))
    zs = np.linspace(0.8, H, n_sec + 1)
    for k in range(n_sec):
        for q in range(4):
            (x0, y0), (x1, y1) = corners[q], corners[(q + 1) % 4]
            _bar(B, P(x0, y0, zs[k + 1]), P(x1, y1, zs[k + 1]), lace, "crane", tint, "crane")
            if k % 2 == 0:
                _bar(B, P(x0, y0, zs[k]), P(x1, y1, zs[k + 1]), lace, "crane", tint, "crane")
            else:
                _bar(B, P(x1, y1, zs[k]), P(x0, y0, zs[k + 1]), lace, "crane", tint, "crane")
    # Slewing unit with the cab on one side; the apex above.
    B.add(*_oriented_box(P, (-1.1, -1.1, H), (1.1, 1.1, H + 1.2)), "crane", tint * 0.8, "crane")
    B.add(*_oriented_box(P, (0.2, 1.1, H + 0.1), (2.0, 2.6, H + 2.3)), "crane", (0.9, 0.9, 0.95), "crane")
    apex_z = H + 1.2 + float(rng.uniform(5.0, 7.0))
    for x, y in corners:
        _bar(B, P(x, y, H + 1.2), P(0, 0, apex_z), chord, "crane", tint, "crane")
    # Jib: two bottom chords and a top chord, laced every 2.5 m.
    zb, zt, hw = H + 1.2, H + 2.6, 0.6
    _bar(B, P(0, -hw, zb), P(jib_len, -hw, zb), chord, "crane", tint, "crane")
    _bar(B, P(0, hw, zb), P(jib_len, hw, zb), chord, "crane", tint, "crane")
    _bar(B, P(0, 0, zt), P(jib_len - 1.0, 0, zt), chord, "crane", tint, "crane")
    xs = np.arange(0.0, jib_len - 1.0, 2.5)
    for i, x in enumerate(xs):
        x2 = min(x + 2.5, jib_len - 1.0)
        _bar(B, P(x, -hw, zb), P(x, hw, zb), lace, "crane", tint, "crane")
        for s in (-hw, hw):
            if i % 2 == 0:
                _bar(B, P(x, s, zb), P(x2, 0, zt), lace, "crane", tint, "crane")
            else:
                _bar(B, P(x, 0, zt), P(x2, s, zb), lace, "crane", tint, "crane")
    # Counter-jib with a walkway and the counterweights at its end.
    for s in (-hw, hw):
        _bar(B, P(0, s, zb), P(-counter_len, s, zb), chord, "crane", tint, "crane")
    B.add(
        *_oriented_box(P, (-counter_len, -hw, zb - 0.05), (-1.1, hw, zb + 0.05)), "crane", tint * 0.7, "crane"
    )
    B.add(
        *_oriented_box(P, (-counter_len, -1.2, zb - 2.6), (-counter_len + 2.4, 1.2, zb)),
        "crane",
        (0.6, 0.6, 0.6),
        "crane",
    )
    # Ties from the apex to the jib and counter-jib.
    _bar(B, P(0, 0, apex_z), P(0.6 * jib_len, 0, zt), 0.06, "crane", tint, "crane")
    _bar(B, P(0, 0, apex_z), P(-counter_len + 1.0, 0, zb), 0.06, "crane", tint, "crane")
    # Trolley, hoist rope and hook block.
    r_t = float(rng.uniform(0.3, 0.9)) * jib_len
    z_hook = float(rng.uniform(clear_z + 1.5, max(clear_z + 1.6, H - 2.0)))
    B.add(*_oriented_box(P, (r_t - 0.6, -0.7, zb - 0.5), (r_t + 0.6, 0.7, zb)), "crane", tint, "crane")
    _bar(B, P(r_t, 0, z_hook + 0.6), P(r_t, 0, zb - 0.5), 0.04, "crane", (0.4, 0.4, 0.4), "crane")
    B.add(
        *_oriented_box(P, (r_t - 0.3, -0.3, z_hook), (r_t + 0.3, 0.3, z_hook + 0.6)), "crane", tint, "crane"
    )
    pl.claim(c[0], c[1], 2.5)
    return {
        "base_xy": [float(c[0]), float(c[1])],
        "height_m": float(H),
        "yaw_deg": float(np.degrees(yaw)),
        "jib_m": float(jib_len),
        "counter_jib_m": float(counter_len),
        "apex_m": float(apex_z),
    }


def _oriented_box(P, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box of the crane's local frame, placed by ``P`` (local -> design)."""
    v, f = box_mesh(np.zeros(3), np.ones(3))
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    local = lo + v * (hi - lo)
    return np.array([P(*p) for p in local]), f


def _along_run(
    rng: np.random.Generator, run: Run, lengths: list[float], gap: tuple[float, float]
) -> list[float]:
    """Start positions along the run for objects of these lengths, spread with random gaps."""
    total = sum(lengths) + gap[1] * max(0, len(lengths) - 1)
    start = run.a0 + rng.uniform(0.0, max(0.0, run.length - total))
    out = []
    for L in lengths:
        out.append(start)
        start += L + rng.uniform(*gap)
    return out


def containers_against(B: SceneBuilder, rng: np.random.Generator, run: Run, n: int, pl: Placer) -> dict:
    """20 ft containers parallel to a facade, 0.5-1.2 m off it, some stacked two high."""
    L, W, Hc = 6.06, 2.44, 2.59
    starts = _along_run(rng, run, [L] * n, (0.3, 2.0))
    stacked = 0
    for s in starts:
        off = float(rng.uniform(0.5, 1.2))
        levels = 2 if rng.random() < 0.4 else 1
        stacked += levels - 1
        for k in range(levels):
            p, q = _pt(run, s, off, k * Hc), _pt(run, s + L, off + W, (k + 1) * Hc)
            B.box(np.minimum(p, q), np.maximum(p, q), "container", rng.uniform(0.5, 1.5, 3))
        x, y = run.point(s + L / 2, off + W / 2)
        pl.claim(x, y, 3.2)
    return {"side": run.side, "n": n, "stacked": stacked}


def site_huts(B: SceneBuilder, rng: np.random.Generator, run: Run, n: int, pl: Placer) -> dict:
    """Modular site cabins side by side against a facade (0.3 m off it), one or two storeys, with
    windows, a door and an outside stair to the upper row."""
    L, W, Hh = 6.0, 3.0, 2.8
    starts = _along_run(rng, run, [L] * n, (0.0, 0.15))
    two = rng.random() < 0.6
    off = 0.3
    tint = rng.uniform(0.85, 1.15, 3)
    for s in starts:
        for k in range(2 if two else 1):
            p, q = _pt(run, s, off, k * Hh + 0.2), _pt(run, s + L, off + W, (k + 1) * Hh + 0.2)
            B.box(np.minimum(p, q), np.maximum(p, q), "hut", tint * rng.uniform(0.95, 1.05))
            for wa in (s + 1.0, s + 3.6):  # windows on the outer face
                p, q = _pt(run, wa, off + W, k * Hh + 1.1), _pt(run, wa + 1.3, off + W + 0.03, k * Hh + 2.2)
                B.box(np.minimum(p, q), np.maximum(p, q), "hut", (1, 1, 1), material="glass")
        x, y = run.point(s + L / 2, off + W / 2)
        pl.claim(x, y, 3.4)
    if two:  # stair at the end of the row
        e = starts[-1] + L
        _bar(
            B,
            _pt(run, e + 0.6, off + W - 0.6, 0.0),
            _pt(run, e + 0.6, off + 0.8, Hh + 0.2),
            0.9,
            "hut",
            (0.7, 0.7, 0.7),
            "steel",
        )
        x, y = run.point(e + 0.6, off + W / 2)
        pl.claim(x, y, 1.5)
    return {"side": run.side, "n": n, "two_storeys": bool(two)}
