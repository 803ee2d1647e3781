"""Non-periodic texture atlases, one per surface class, and their world-position lookup.

Periodic textures gave false SIFT matches (FIELD-NOTES), so each class gets its own atlas of
random shapes at several scales, looked up by design-frame position (triplanar by the dominant
normal axis). The lookup shears the 2D coordinates by the third one, so parallel faces (the two
sides of a wall, every slab top) see different parts of the atlas, and a second, incommensurate
low-frequency lookup modulates it, so nothing repeats within a survey.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Atlas:
    image: np.ndarray
    """[S,S,3] float32 albedo in [0,1] (RGB)."""
    texel_m: float
    """Metres per atlas pixel."""
    modulation: np.ndarray
    """[M,M] float32 low-frequency brightness factor around 1."""
    modulation_texel_m: float


def _smooth_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Band-limited noise: a small random grid upsampled (no tiling, no period)."""
    g = rng.standard_normal((cells + 3, cells + 3)).astype(np.float32)
    big = cv2.resize(g, (size + 3 * size // cells, size + 3 * size // cells), interpolation=cv2.INTER_CUBIC)
    o = size // cells
    out = big[o : o + size, o : o + size]
    return out / (out.std() + 1e-6)


def _blobs(
    rng: np.random.Generator, canvas: np.ndarray, n: int, r_min: float, r_max: float, amp: float
) -> None:
    """Random filled ellipses with random brightness offsets (log-uniform sizes)."""
    S = canvas.shape[0]
    for _ in range(n):
        c = (int(rng.integers(S)), int(rng.integers(S)))
        ax = (
            max(1, int(np.exp(rng.uniform(np.log(r_min), np.log(r_max))))),
            max(1, int(np.exp(rng.uniform(np.log(r_min), np.log(r_max))))),
        )
        cv2.ellipse(canvas, c, ax, float(rng.uniform(0, 180)), 0, 360, float(rng.uniform(-amp, amp)), -1)


def _concrete(rng: np.random.Generator, S: int, texel: float) -> np.ndarray:
    L = np.zeros((S, S), np.float32)
    # Formwork panels (about 1.2 x 2.4 m) placed at random, each a slightly different shade with a
    # dark joint outline; tie holes inside. Random placement keeps the pattern aperiodic.
    pw, ph = 1.2 / texel, 2.4 / texel
    for _ in range(int(0.9 * S * S / (pw * ph))):
        x, y = rng.uniform(0, S, 2)
        w, hgt = (pw, ph) if rng.random() < 0.5 else (ph, pw)
        w *= rng.uniform(0.6, 1.2)
        hgt *= rng.uniform(0.6, 1.2)
        p0 = (int(x), int(y))
        p1 = (int(x + w), int(y + hgt))
        cv2.rectangle(L, p0, p1, float(rng.uniform(-0.12, 0.12)), -1)
        cv2.rectangle(L, p0, p1, -0.25, max(1, int(0.02 / texel)))
        for _k in range(int(rng.integers(2, 6))):
            hx, hy = int(x + rng.uniform(0.15, 0.85) * w), int(y + rng.uniform(0.15, 0.85) * hgt)
            cv2.circle(L, (hx, hy), max(1, int(0.03 / texel)), -0.35, -1)
    # Stains and water marks at several scales, and vertical drip streaks.
    _blobs(rng, L, int(S * S / 4000), 0.1 / texel, 1.5 / texel, 0.18)
    for _ in range(int(S * S / 20000)):
        x, y = int(rng.integers(S)), int(rng.integers(S))
        cv2.line(
            L,
            (x, y),
            (x + int(rng.integers(-3, 4)), y + int(rng.uniform(0.5, 3.0) / texel)),
            float(rng.uniform(-0.25, -0.08)),
            max(1, int(rng.uniform(0.02, 0.08) / texel)),
        )
    L = cv2.GaussianBlur(L, (0, 0), 1.0)
    L += 0.25 * _smooth_noise(rng, S, max(4, int(S * texel / 3.0)))
    L += 0.05 * rng.standard_normal((S, S)).astype(np.float32)
    base = np.array([0.60, 0.59, 0.56], np.float32)
    return np.clip(base * (1.0 + 0.8 * L[..., None]), 0.02, 1.0)


def _ground(rng: np.random.Generator, S: int, texel: float) -> np.ndarray:
    L = 0.35 * _smooth_noise(rng, S, max(4, int(S * texel / 6.0)))
    L += 0.2 * _smooth_noise(rng, S, max(4, int(S * texel / 1.5)))
    _blobs(rng, L, int(S * S / 900), 0.15 / texel, 1.2 / texel, 0.35)
    # Tyre tracks: long dark random curves.
    for _ in range(40):
        pts = [rng.uniform(0, S, 2)]
        ang = rng.uniform(0, 2 * np.pi)
        for _k in range(30):
            ang += rng.normal(0, 0.15)
            pts.append(pts[-1] + 1.5 / texel * np.array([np.cos(ang), np.sin(ang)]))
        cv2.polylines(L, [np.array(pts, np.int32)], False, -0.3, max(1, int(0.3 / texel)))
    L = cv2.GaussianBlur(L, (0, 0), 0.8)
    L += 0.08 * rng.standard_normal((S, S)).astype(np.float32)
    hue = 0.5 + 0.5 * _smooth_noise(rng, S, max(4, int(S * texel / 10.0)))[..., None]
    c0 = np.array([0.46, 0.39, 0.30], np.float32)
    c1 = np.array([0.38, 0.37, 0.33], np.float32)
    base = c0 * np.clip(hue, 0, 1) + c1 * (1 - np.clip(hue, 0, 1))
    return np.clip(base * (1.0 + 0.9 * L[..., None]), 0.02, 1.0)


def _generic(
    rng: np.random.Generator, S: int, texel: float, color: tuple[float, float, float], amp: float
) -> np.ndarray:
    L = 0.25 * _smooth_noise(rng, S, max(4, int(S * texel / 1.0)))
    _blobs(rng, L, int(S * S / 1500), 0.05 / texel, 0.6 / texel, amp)
    L = cv2.GaussianBlur(L, (0, 0), 0.8)
    L += 0.05 * rng.standard_normal((S, S)).astype(np.float32)
    return np.clip(np.array(color, np.float32) * (1.0 + L[..., None]), 0.02, 1.0)


def _masonry(rng: np.random.Generator, S: int, texel: float) -> np.ndarray:
    """Brick in running bond: each brick its own shade, mortar joints, weathering at several scales.

    The courses are periodic as real brickwork is; the per-brick shades and the stains are not.
    """
    L = np.full((S, S), -0.35, np.float32)  # mortar
    bw, bh, joint = 0.225 / texel, 0.075 / texel, max(1, round(0.01 / texel))
    for row in range(int(S / bh) + 1):
        y0 = int(row * bh)
        off = 0.5 * bw * (row % 2) + rng.uniform(-0.03, 0.03) * bw
        x = -off
        while x < S:
            cv2.rectangle(
                L, (int(x), y0), (int(x + bw) - joint, y0 + int(bh) - joint), float(rng.normal(0.0, 0.14)), -1
            )
            x += bw
    _blobs(rng, L, int(S * S / 6000), 0.15 / texel, 2.0 / texel, 0.15)
    L = cv2.GaussianBlur(L, (0, 0), 0.7)
    L += 0.22 * _smooth_noise(rng, S, max(4, int(S * texel / 2.0)))
    L += 0.04 * rng.standard_normal((S, S)).astype(np.float32)
    base = np.array([0.58, 0.33, 0.24], np.float32)
    return np.clip(base * (1.0 + 0.8 * L[..., None]), 0.02, 1.0)


def _cladding(rng: np.random.Generator, S: int, texel: float) -> np.ndarray:
    """Metal sandwich panels about 1 m wide, each its own shade, with joints and dirt."""
    L = np.zeros((S, S), np.float32)
    x = 0.0
    while x < S:
        w = rng.uniform(0.9, 1.2) / texel
        cv2.rectangle(L, (int(x), 0), (int(x + w), S), float(rng.normal(0.0, 0.08)), -1)
        cv2.line(L, (int(x), 0), (int(x), S), -0.3, max(1, int(0.02 / texel)))
        x += w
    _blobs(rng, L, int(S * S / 5000), 0.1 / texel, 1.5 / texel, 0.12)
    L = cv2.GaussianBlur(L, (0, 0), 0.8)
    L += 0.15 * _smooth_noise(rng, S, max(4, int(S * texel / 2.0)))
    L += 0.03 * rng.standard_normal((S, S)).astype(np.float32)
    base = np.array([0.70, 0.72, 0.74], np.float32)
    return np.clip(base * (1.0 + 0.8 * L[..., None]), 0.02, 1.0)


def _plain(rng: np.random.Generator, S: int, color: tuple[float, float, float], amp: float) -> np.ndarray:
    """A nearly uniform surface (a roof membrane or screed): too little texture for stereo."""
    L = amp * _smooth_noise(rng, S, 8)
    return np.clip(np.array(color, np.float32) * (1.0 + L[..., None]), 0.02, 1.0)


CLASS_STYLE: dict[str, tuple[tuple[float, float, float], float]] = {
    "tree": ((0.22, 0.36, 0.16), 0.5),
    "car": ((0.55, 0.55, 0.58), 0.25),
    "container": ((0.62, 0.40, 0.25), 0.35),
    "crane": ((0.85, 0.70, 0.15), 0.3),
    "fence": ((0.55, 0.57, 0.55), 0.35),
    "material": ((0.50, 0.42, 0.35), 0.45),
    "steel": ((0.42, 0.46, 0.52), 0.3),
    "scaffold": ((0.70, 0.71, 0.72), 0.25),
    "timber": ((0.62, 0.50, 0.34), 0.4),
    "hut": ((0.80, 0.82, 0.80), 0.3),
    "glass": ((0.16, 0.20, 0.24), 0.15),
}


def make_atlases(rng: np.random.Generator, class_names: list[str], size: int = 2048) -> dict[str, Atlas]:
    """One atlas per surface class; building and ground get larger texels and full size."""
    out: dict[str, Atlas] = {}
    for name in class_names:
        r = np.random.default_rng(rng.integers(2**63))
        if name == "building":
            S, texel = size, 0.03
            img = _concrete(r, S, texel)
        elif name == "ground":
            S, texel = size, 0.09
            img = _ground(r, S, texel)
        elif name == "masonry":
            S, texel = size, 0.012
            img = _masonry(r, S, texel)
        elif name == "cladding":
            S, texel = size // 2, 0.02
            img = _cladding(r, S, texel)
        elif name == "roof":
            S, texel = size // 4, 0.1
            img = _plain(r, S, (0.52, 0.52, 0.50), 0.012)
        else:
            S, texel = size // 2, 0.025
            color, amp = CLASS_STYLE.get(name, ((0.5, 0.5, 0.5), 0.3))
            img = _generic(r, S, texel, color, amp)
        # A roof membrane stays nearly uniform at every scale (no stereo texture at all).
        mod = 1.0 + (0.01 if name == "roof" else 0.15) * _smooth_noise(r, 256, 16)
        # Modulation period (256 x 0.41 m) incommensurate with the atlases' own periods.
        out[name] = Atlas(img.astype(np.float32), texel, mod.astype(np.float32), 0.41)
    return out


# Shear factors for the triplanar lookup (irrational-looking so no two planes coincide).
_SHEAR = np.array([[0.7310, 1.3770], [0.6130, 1.2910], [0.5290, 1.7110]])


def planar_coords(p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """[N,3] design-frame points and normals -> [N,2] metric texture coordinates."""
    a = np.argmax(np.abs(n), axis=1)
    sign = np.where(np.take_along_axis(n, a[:, None], 1)[:, 0] >= 0, 1.0, -1.0)
    # Per-axis (in-plane i, in-plane j, normal axis) picked by index, no masks over all samples.
    ii = np.array([1, 0, 0])[a]
    jj = np.array([2, 2, 1])[a]
    k = np.take_along_axis(p, a[:, None], 1)[:, 0]
    uv = np.empty((len(p), 2), np.float64)
    uv[:, 0] = np.take_along_axis(p, ii[:, None], 1)[:, 0] + _SHEAR[a, 0] * k + 17.3 * sign + 41.0 * a
    uv[:, 1] = np.take_along_axis(p, jj[:, None], 1)[:, 0] + _SHEAR[a, 1] * k + 29.1 * sign + 23.0 * a
    return uv


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """cv2.remap over a flat list of points (reshaped into rows: remap caps each side at 32767)."""
    n = len(mx)
    w = 1024
    pad = (-n) % w
    mx = np.concatenate([mx, np.zeros(pad, np.float32)]).reshape(-1, w)
    my = np.concatenate([my, np.zeros(pad, np.float32)]).reshape(-1, w)
    out = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
    return out.reshape(-1, *img.shape[2:])[:n]


def sample(atlas: Atlas, uv_m: np.ndarray) -> np.ndarray:
    """Bilinear albedo [N,3] at metric texture coordinates (wrapping beyond the atlas)."""
    S = atlas.image.shape[0]
    m = uv_m / atlas.texel_m
    col = _remap(atlas.image, np.mod(m[:, 0], S).astype(np.float32), np.mod(m[:, 1], S).astype(np.float32))
    M = atlas.modulation.shape[0]
    q = uv_m / atlas.modulation_texel_m
    mod = _remap(
        atlas.modulation, np.mod(q[:, 0], M).astype(np.float32), np.mod(q[:, 1], M).astype(np.float32)
    )
    return col * mod.reshape(-1, 1)
