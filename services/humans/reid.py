"""Identities: Hungarian matching across shot changes, IoU tracking within shots, one id per person.

* `match`: linear assignment on a cost matrix with a no-match threshold.
* `triangulation_cost`: the paper's baseline cost, the mean reprojection error of the pair's joints
  triangulated by DLT from the two calibrated views.
* `track_shot`: frame-to-frame tracking inside a shot by box IoU blended with keypoint similarity.
* `assign_identities`: union of within-shot tracks through the shot-change matches -> global ids.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from services.humans import skeleton
from services.humans.cameras import Camera, triangulate_dlt
from services.humans.config import TrackerConfig
from shared.contracts.keypoints import PersonKeypoints
from services.humans.keypoints.io import stack


@dataclasses.dataclass(frozen=True)
class Match:
    i: int
    j: int
    cost: float


def match(cost: np.ndarray, threshold: float) -> list[Match]:
    """Minimum-cost one-to-one assignment with a no-match option; pairs costing more than `threshold`
    (or inf/NaN) are never matched.

    Leaving a detection unmatched costs threshold / 2 on each side, so a pair is matched exactly when
    that beats leaving both alone, and the assignment is optimal with unmatched detections included:
    a plain assignment thresholded afterwards can trade a good pair for two mediocre ones (costs
    [[0.02, 0.15], [0.06, 0.20]] at threshold 0.15: (0,1)+(1,0) = 0.21 beats (0,0)+(1,1), but
    (0,0) alone, 0.02 + 0.15, is better still).
    """
    cost = np.asarray(cost, dtype=float)
    if cost.size == 0:
        return []
    M, N = cost.shape
    finite = np.isfinite(cost)
    big = (float(cost[finite].max()) if finite.any() else 0.0) + 2.0 * threshold + 1.0
    half = 0.5 * threshold
    full = np.full((M + N, N + M), big)
    full[:M, :N] = np.where(finite, cost, big)
    full[:M, N:] = np.where(np.eye(M, dtype=bool), half, big)  # row i left unmatched
    full[M:, :N] = np.where(np.eye(N, dtype=bool), half, big)  # column j left unmatched
    full[M:, N:] = 0.0
    rows, cols = linear_sum_assignment(full)
    return [Match(int(i), int(j), float(cost[i, j])) for i, j in zip(rows, cols)
            if i < M and j < N and finite[i, j] and cost[i, j] <= threshold]


def triangulation_cost(
    cam_a: Camera,
    people_a: Sequence[PersonKeypoints],
    cam_b: Camera,
    people_b: Sequence[PersonKeypoints],
    min_common: int = 4,
    cap: float = 0.5,
) -> np.ndarray:
    """[M,N] baseline cost: triangulate the joints both detections see, reproject into both views,
    mean error / person size (each joint capped at `cap`), averaged over the views. Joints landing
    behind a camera count as `cap`. Pairs with fewer than `min_common` common joints cost inf."""
    ka, ca, sa = stack(people_a)
    kb, cb, sb = stack(people_b)
    M, N = len(ka), len(kb)
    out = np.full((M, N), np.inf)
    if M == 0 or N == 0:
        return out
    P = np.stack([cam_a.P, cam_b.P])
    for i in range(M):
        for j in range(N):
            both = (ca[i] > 0) & (cb[j] > 0)
            if both.sum() < min_common:
                continue
            pts = triangulate_dlt(
                np.broadcast_to(P, (skeleton.NUM_JOINTS, 2, 3, 4)), np.stack([ka[i], kb[j]], 1), np.stack([ca[i], cb[j]], 1)
            )
            errs = []
            for cam, k, s in ((cam_a, ka[i], sa[i]), (cam_b, kb[j], sb[j])):
                x = np.nan_to_num(pts[both])
                e = np.minimum(np.linalg.norm(cam.project(x) - k[both], axis=-1) / s, cap)
                e = np.where(cam.to_camera(x)[:, 2] > 0, e, cap)
                errs.append(float(e.mean()))
            out[i, j] = float(np.mean(errs))
    return out


# ----------------------------------------------------------------------------- within-shot tracking
def keypoint_similarity(a: PersonKeypoints, b: PersonKeypoints, kappa: float = 0.1) -> float:
    """OKS-like similarity in [0,1]: mean exp(-d^2 / (2 (kappa * size)^2)) over joints both see."""
    both = (a.conf() > 0) & (b.conf() > 0)
    if not both.any():
        return 0.0
    size = 0.5 * (a.scale() + b.scale())
    d2 = ((a.xy()[both] - b.xy()[both]) ** 2).sum(-1)
    return float(np.exp(-d2 / (2 * (kappa * size) ** 2)).mean())


def track_shot(frames: Sequence[Sequence[PersonKeypoints]], config: TrackerConfig | None = None) -> list[list[int]]:
    """Track ids (0, 1, ... within the shot) for every detection of every frame of one shot."""
    cfg = config or TrackerConfig()
    ids: list[list[int]] = []
    last: dict[int, tuple[int, PersonKeypoints]] = {}  # track -> (frame index, detection)
    next_id = 0
    for f, people in enumerate(frames):
        live = [t for t, (seen, _) in last.items() if f - seen <= cfg.max_gap + 1]
        frame_ids = [-1] * len(people)
        if live and people:
            sim = np.zeros((len(people), len(live)))
            for a, p in enumerate(people):
                for b, t in enumerate(live):
                    q = last[t][1]
                    sim[a, b] = (1 - cfg.keypoint_weight) * p.box.iou(q.box) + cfg.keypoint_weight * keypoint_similarity(p, q, cfg.oks_kappa)
            for m in match(1.0 - sim, 1.0 - cfg.min_similarity):
                frame_ids[m.i] = live[m.j]
        for a, p in enumerate(people):
            if frame_ids[a] < 0:
                frame_ids[a] = next_id
                next_id += 1
            last[frame_ids[a]] = (f, p)
        ids.append(frame_ids)
    return ids


@dataclasses.dataclass(frozen=True)
class ShotChangeLink:
    """Matches between detections of a frame ending shot `shot_a` and a frame starting `shot_b`,
    expressed as within-shot track ids."""

    shot_a: str
    shot_b: str
    tracks: tuple[tuple[int, int], ...]  # (track in shot_a, track in shot_b)


def assign_identities(shot_tracks: dict[str, set[int]], links: Sequence[ShotChangeLink]) -> dict[tuple[str, int], int]:
    """One global person id per (shot, track), merging tracks linked across shot changes.

    A merge that would put two tracks of the same shot under one id (contradictory links) is refused:
    the same person cannot be two tracks at once.
    """
    parent: dict[tuple[str, int], tuple[str, int]] = {}
    members: dict[tuple[str, int], set[tuple[str, int]]] = {}
    for shot, tracks in shot_tracks.items():
        for t in tracks:
            parent[(shot, t)] = (shot, t)
            members[(shot, t)] = {(shot, t)}

    def find(x: tuple[str, int]) -> tuple[str, int]:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for link in links:
        for ta, tb in link.tracks:
            a, b = (link.shot_a, ta), (link.shot_b, tb)
            if a not in parent or b not in parent:
                continue
            ra, rb = find(a), find(b)
            if ra == rb:
                continue
            shots_a = {s for s, _ in members[ra]}
            if shots_a & {s for s, _ in members[rb]}:
                continue
            parent[rb] = ra
            members[ra] |= members.pop(rb)
    roots = sorted({find(x) for x in parent})
    number = {r: i for i, r in enumerate(roots)}
    return {x: number[find(x)] for x in parent}
