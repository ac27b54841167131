"""Similarity transforms (scale, rotation, translation) and their least-squares estimate (Umeyama 1991)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Similarity:
    scale: float
    rotation: np.ndarray  # 3x3
    translation: np.ndarray  # 3

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation

    def apply_c2w(self, c2w: np.ndarray) -> np.ndarray:
        """Move a camera-to-world pose into the target frame (rotation part stays orthonormal)."""
        out = np.eye(4)
        out[:3, :3] = self.rotation @ c2w[:3, :3]
        out[:3, 3] = self.apply(c2w[:3, 3])
        return out

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = self.translation
        return m


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> Similarity:
    """The similarity minimising sum w_i ||dst_i - (s R src_i + t)||^2 (w_i = 1 without `weights`)."""
    src = np.asarray(src, dtype=float)
    dst = np.asarray(dst, dtype=float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need matching Nx3 point sets with N >= 3, got {src.shape} and {dst.shape}")
    w = np.full(len(src), 1.0 / len(src)) if weights is None else np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1] = -1
    rot = u @ np.diag(sign) @ vt
    var_s = float((w * (xs * xs).sum(1)).sum())
    scale = float((d * sign).sum() / var_s) if var_s > 0 else 1.0
    return Similarity(scale=scale, rotation=rot, translation=mu_d - scale * rot @ mu_s)


def apply_similarity(sim: Similarity, points: np.ndarray) -> np.ndarray:
    return sim.apply(points)
