"""Evaluation metrics: 3D joint errors, 2D PCK, re-identification precision/recall/F1.

PCK@alpha uses the *torso diameter* as reference size: the mean of the two shoulder-to-opposite-hip
distances of the reference pose (2D). A joint is correct when its error is below alpha times that.
(Head-based PCKh needs a head top, which the 23-joint skeleton lacks.)
"""

from __future__ import annotations

import dataclasses
from typing import Iterable

import numpy as np

from services.humans import skeleton


def _mask(shape: tuple[int, ...], mask: np.ndarray | None) -> np.ndarray:
    return np.ones(shape, bool) if mask is None else np.asarray(mask, bool)


def mpjpe(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Mean per-joint position error per sample: pred/gt [...,J,3], mask [...,J] -> [...] (units of input)."""
    m = _mask(pred.shape[:-1], mask)
    d = np.linalg.norm(pred - gt, axis=-1)
    m = m & np.isfinite(d)
    total = np.where(m, d, 0.0).sum(-1)
    return np.where(m.any(-1), total / np.maximum(m.sum(-1), 1), np.nan)


def procrustes_align(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """pred [J,3] aligned to gt by the similarity (rotation, translation, scale) minimising the error."""
    m = _mask(pred.shape[:-1], mask) & np.isfinite(pred).all(-1) & np.isfinite(gt).all(-1)
    p, g = pred[m], gt[m]
    mu_p, mu_g = p.mean(0), g.mean(0)
    xp, xg = p - mu_p, g - mu_g
    u, d, vt = np.linalg.svd(xg.T @ xp)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1] = -1
    R = u @ np.diag(sign) @ vt
    s = (d * sign).sum() / max((xp**2).sum(), 1e-12)
    return s * (pred - mu_p) @ R.T + mu_g


def pa_mpjpe(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """MPJPE after per-sample Procrustes alignment with scale: pred/gt [N,J,3] (or [J,3])."""
    single = pred.ndim == 2
    P, G = (pred[None], gt[None]) if single else (pred, gt)
    M = _mask(P.shape[:-1], None if mask is None else (mask[None] if single else mask))
    out = np.array([mpjpe(procrustes_align(p, g, m), g, m) if m.sum() >= 3 else np.nan for p, g, m in zip(P, G, M)])
    return out[0] if single else out


def torso_size(points2d: np.ndarray, conf: np.ndarray | None = None) -> float:
    """Mean of |left_shoulder - right_hip| and |right_shoulder - left_hip| (those that are seen)."""
    ls, rs, lh, rh = skeleton.TORSO
    seen = np.ones(len(points2d), bool) if conf is None else np.asarray(conf) > 0
    sizes = [np.linalg.norm(points2d[a] - points2d[b]) for a, b in ((ls, rh), (rs, lh)) if seen[a] and seen[b]]
    return float(np.mean(sizes)) if sizes else float("nan")


def pck(pred2d: np.ndarray, gt2d: np.ndarray, gt_conf: np.ndarray, alpha: float = 0.5) -> tuple[float, int]:
    """(fraction of correct joints, joints counted) over samples pred2d/gt2d [N,J,2], gt_conf [N,J]
    (joints with gt_conf 0 are not counted; samples without a torso are skipped)."""
    if np.ndim(pred2d) == 2:
        pred2d, gt2d, gt_conf = pred2d[None], gt2d[None], np.asarray(gt_conf)[None]
    hits, total = 0, 0
    for p, g, c in zip(pred2d, gt2d, gt_conf):
        ref = torso_size(g, c)
        if not np.isfinite(ref) or ref <= 0:
            continue
        seen = c > 0
        d = np.linalg.norm(p[seen] - g[seen], axis=-1)
        hits += int((d <= alpha * ref).sum())
        total += int(seen.sum())
    return (hits / total if total else float("nan")), total


@dataclasses.dataclass(frozen=True)
class PRF:
    precision: float
    recall: float
    f1: float
    true_positives: int
    predicted: int
    actual: int


def reid_prf(predicted: Iterable[tuple[int, int]], actual: Iterable[tuple[int, int]]) -> PRF:
    """Precision / recall / F1 of predicted cross-shot pairs against the true pairs."""
    pred, true = set(map(tuple, predicted)), set(map(tuple, actual))
    tp = len(pred & true)
    p = tp / len(pred) if pred else (1.0 if not true else 0.0)
    r = tp / len(true) if true else 1.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return PRF(p, r, f, tp, len(pred), len(true))
