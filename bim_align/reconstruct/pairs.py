"""Which image pairs SfM matches in a survey too large for exhaustive matching, without GPS.

A flight is a sequence: each photo is matched to its ``overlap`` successors and to those 2, 4, 8,
... further on (COLMAP's quadratic overlap), so the number of pairs grows as N log N. Where the
flight comes back over the same place (the next flight line, the end of an orbit) the sequence
gives no pair; a retrieval step finds those: a small visual vocabulary is fitted to a sample of the
survey's own SIFT descriptors (no vocabulary-tree file needed), each photo becomes a tf-idf
bag-of-words vector, and each photo is also paired with its ``retrieval`` most similar photos
outside its sequence window. Geometric verification then drops the wrong ones.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def sequence_pairs(n: int, overlap: int, quadratic: bool = True) -> set[tuple[int, int]]:
    """(i, j), i < j, of each image with its ``overlap`` successors and, if ``quadratic``, those 2^k further on."""
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for d in range(1, overlap + 1):
            if i + d < n:
                pairs.add((i, i + d))
        if quadratic:
            d = 1
            while i + d < n:
                if d > overlap:
                    pairs.add((i, i + d))
                d *= 2
    return pairs


def bag_of_words(
    descriptors: Sequence[np.ndarray], words: int = 256, per_image: int = 512, seed: int = 0
) -> np.ndarray:
    """L2-normalised tf-idf bag-of-words vectors [N, words] of the images' SIFT descriptors [n_i, 128].

    The vocabulary is k-means on up to ``per_image`` seeded-random descriptors of each image;
    an image without descriptors gets a zero vector.
    """
    import cv2

    rng = np.random.default_rng(seed)
    samples = []
    for d in descriptors:
        d = np.asarray(d, np.float32).reshape(-1, 128)
        samples.append(d[rng.choice(len(d), per_image, replace=False)] if len(d) > per_image else d)
    pool = np.concatenate([s for s in samples if len(s)] or [np.zeros((0, 128), np.float32)])
    k = int(min(words, max(len(pool) // 8, 1)))
    if len(pool) < 2 or k < 2:
        return np.zeros((len(descriptors), max(k, 1)))
    cv2.setRNGSeed(seed)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 10, 1e-3)
    _, _, centres = cv2.kmeans(pool, k, None, crit, 1, cv2.KMEANS_PP_CENTERS)
    c2 = (centres**2).sum(1)
    tf = np.zeros((len(descriptors), k))
    for i, s in enumerate(samples):
        if len(s):
            word = np.argmin(c2[None] - 2.0 * s @ centres.T, axis=1)
            tf[i] = np.bincount(word, minlength=k) / len(s)
    idf = np.log(len(descriptors) / np.maximum((tf > 0).sum(0), 1))
    v = tf * idf
    norm = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, norm, out=np.zeros_like(v), where=norm > 0)


def retrieval_pairs(vectors: np.ndarray, k: int, min_gap: int) -> set[tuple[int, int]]:
    """(i, j), i < j: each image with its ``k`` most similar images at least ``min_gap`` apart in the sequence."""
    v = np.asarray(vectors, np.float64)
    n = len(v)
    if k <= 0 or n < 2:
        return set()
    sim = v @ v.T
    idx = np.arange(n)
    sim[np.abs(idx[:, None] - idx[None]) < max(min_gap, 1)] = -np.inf
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in np.argsort(-sim[i])[:k]:
            if np.isfinite(sim[i, j]) and sim[i, j] > 0:
                pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs


def write_pair_list(path: str | Path, names: Sequence[str], pairs: set[tuple[int, int]]) -> int:
    """COLMAP's match list (one 'name_a name_b' per line); returns the number of pairs written."""
    lines = [f"{names[i]} {names[j]}" for i, j in sorted(pairs)]
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))
    return len(lines)
