"""View selection for NeRF-W: cluster cameras by position and viewing direction, keep the least-occluded frame.

Each registered camera becomes the feature [normalised centre, λ · viewing direction]; k-means
groups them and, per cluster, the frame with the fewest person-mask pixels is kept (ties: the
one nearest the cluster centre), so the set is seen from everywhere with as few actors as possible.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from services.nerf.config import ViewSelectionConfig
from services.nerf.data import find_image
from shared.contracts.cameras import CamerasFile
from shared.errors import InputError


def camera_features(centers: np.ndarray, directions: np.ndarray, direction_weight: float) -> np.ndarray:
    """[centre normalised to zero mean and unit RMS radius, λ · unit direction]."""
    c = centers - centers.mean(axis=0)
    rms = float(np.sqrt((c**2).sum(axis=1).mean()))
    c = c / rms if rms > 1e-12 else c
    d = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return np.concatenate([c, direction_weight * d], axis=1)


def kmeans(x: np.ndarray, k: int, iters: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """k-means++ seeding, then Lloyd iterations; empty clusters are re-seeded at the farthest point."""
    rng = np.random.default_rng(seed)
    n = len(x)
    centers = [x[rng.integers(n)]]
    for _ in range(1, k):
        d2 = np.min(((x[:, None] - np.asarray(centers)[None]) ** 2).sum(-1), axis=1)
        probs = d2 / d2.sum() if d2.sum() > 0 else np.full(n, 1.0 / n)
        centers.append(x[rng.choice(n, p=probs)])
    cent = np.asarray(centers, dtype=float)
    labels = np.zeros(n, dtype=np.int64)
    for _ in range(iters):
        dist = ((x[:, None] - cent[None]) ** 2).sum(-1)
        labels = dist.argmin(axis=1)
        new = cent.copy()
        for j in range(k):
            members = x[labels == j]
            if len(members):
                new[j] = members.mean(axis=0)
            else:
                far = dist[np.arange(n), labels].argmax()
                new[j] = x[far]
                labels[far] = j
        if np.allclose(new, cent):
            break
        cent = new
    labels = ((x[:, None] - cent[None]) ** 2).sum(-1).argmin(axis=1)
    return labels, cent


def select_views(
    cameras: CamerasFile,
    mask_pixels: Mapping[str, int] | None = None,
    config: ViewSelectionConfig | None = None,
) -> list[str]:
    """Image names of the chosen views, in the order of `cameras.frames`."""
    cfg = config or ViewSelectionConfig()
    frames = cameras.registered()
    if not frames:
        raise InputError("no registered cameras to select views from")
    k = min(len(frames), cfg.num_views or cfg.max_views)
    if k >= len(frames):
        return [f.image_name for f in frames]
    c2w = np.stack([f.c2w() for f in frames])
    feats = camera_features(c2w[:, :3, 3], c2w[:, :3, 2], cfg.direction_weight)  # OpenCV: +z looks forward
    labels, cent = kmeans(feats, k, cfg.kmeans_iters, cfg.seed)
    counts = np.asarray([(mask_pixels or {}).get(f.image_name, 0) for f in frames], dtype=float)
    chosen = []
    for j in range(k):
        members = np.nonzero(labels == j)[0]
        if len(members) == 0:
            continue
        dist = ((feats[members] - cent[j]) ** 2).sum(-1)
        best = members[np.lexsort((dist, counts[members]))[0]]
        chosen.append(int(best))
    return [frames[i].image_name for i in sorted(chosen)]


def count_mask_pixels(
    mask_dir: Path, names: list[str], mask_names: Mapping[str, str | None] | None = None
) -> dict[str, int]:
    """Person pixels (mask > 127) per image; images without a mask file count 0."""
    out = {}
    for name in names:
        key = (mask_names or {}).get(name) or Path(name).stem + ".png"
        path = find_image(Path(mask_dir), key)
        m = None if path is None else cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        out[name] = 0 if m is None else int((m > 127).sum())
    return out
