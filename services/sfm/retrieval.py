"""Image retrieval for scalable pair selection: VLAD over the episode's own SIFT descriptors.

No vocabulary file ships with pycolmap, so a small codebook is learnt from the episode itself; for a few
thousand frames this costs seconds and replaces the O(n^2) exhaustive matching.
"""

from __future__ import annotations

import cv2
import numpy as np


def _root_sift(desc: np.ndarray) -> np.ndarray:
    d = desc.astype(np.float32)
    d /= np.abs(d).sum(axis=1, keepdims=True) + 1e-8
    return np.sqrt(d)


def learn_codebook(descriptors: list[np.ndarray], k: int = 32, per_image: int = 300, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sample = []
    for d in descriptors:
        if len(d):
            idx = rng.choice(len(d), size=min(per_image, len(d)), replace=False)
            sample.append(_root_sift(d[idx]))
    data = np.concatenate(sample).astype(np.float32)
    k = min(k, len(data))
    cv2.setRNGSeed(seed)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
    _, _, centers = cv2.kmeans(data, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    return centers


def vlad(desc: np.ndarray, codebook: np.ndarray, max_desc: int = 3000) -> np.ndarray:
    k, dim = codebook.shape
    if len(desc) == 0:
        return np.zeros(k * dim, dtype=np.float32)
    d = _root_sift(desc[:max_desc])
    dist = ((d[:, None, :] - codebook[None]) ** 2).sum(-1)
    assign = dist.argmin(1)
    v = np.zeros((k, dim), dtype=np.float32)
    np.add.at(v, assign, d - codebook[assign])
    v /= np.linalg.norm(v, axis=1, keepdims=True) + 1e-8  # intra-normalisation
    v = v.ravel()
    v = np.sign(v) * np.sqrt(np.abs(v))
    return v / (np.linalg.norm(v) + 1e-8)


def similarity_matrix(descriptors: list[np.ndarray], k: int = 32, seed: int = 0) -> np.ndarray:
    codebook = learn_codebook(descriptors, k=k, seed=seed)
    g = np.stack([vlad(d, codebook) for d in descriptors])
    return g @ g.T


def top_k_pairs(sim: np.ndarray, k: int) -> set[tuple[int, int]]:
    n = len(sim)
    s = sim.copy()
    np.fill_diagonal(s, -np.inf)
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in np.argsort(-s[i])[: min(k, n - 1)]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return pairs


def sequential_pairs(n: int, overlap: int) -> set[tuple[int, int]]:
    return {(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))}
