"""Identities: Hungarian matching across shot changes, IoU tracking within shots, one id per person.

* `match`: linear assignment on a cost matrix with a no-match threshold.
* `triangulation_cost`: the paper's baseline cost, the mean reprojection error of the pair's joints
  triangulated by DLT from the two calibrated views.
* `occlusion_aware_cost`: the multi-shot pair cost with occlusion taken into account (depth order of the
  fitted bodies, the joints a nearer person hides).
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
from services.humans.fit.config import OcclusionConfig
from services.humans.fit.multishot import MultiShotResult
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


def _pelvis(joints: np.ndarray) -> np.ndarray:
    return joints[[skeleton.JOINT_INDEX["left_hip"], skeleton.JOINT_INDEX["right_hip"]]].mean(0)


def _view_error(cam: Camera, joints: np.ndarray, person: PersonKeypoints, keep: np.ndarray, cap: float) -> float:
    """The fit's normalised reprojection error in one view over the joints `keep` (as the fitter's reproj_norm)."""
    c = person.conf() * keep
    if c.sum() <= 0:
        return float("inf")
    err = np.minimum(np.linalg.norm(cam.project(joints) - person.xy(), axis=-1) / person.scale(), cap)
    return float((c * err).sum() / c.sum())


def occlusion_aware_cost(result: MultiShotResult, cam_a: Camera, people_a: Sequence[PersonKeypoints], cam_b: Camera,
                         people_b: Sequence[PersonKeypoints], config: OcclusionConfig, cap: float = 0.5,
                         min_common: int = 4) -> np.ndarray:
    """[M,N] multi-shot pair costs with occlusion taken into account (calibrated: bodies in one world).

    Each detection's own body is the body of its cheapest pair, where that pair fits (`own_max_cost`) and
    is clearly the cheapest (`own_margin`); other detections have none. For pair (i, j) and each of its views:
    * one 3D person, one detection per view: when another detection of the view has its own body within
      `same_person_m` of the pair's body, fitted at a lower cost, the pair is that detection's person, not
      this one's: the pair costs inf (a person hidden behind another, whose detection carries the
      visible person's keypoints, does not take the visible person's match). (Box agreement decided it
      wrongly twice on panoptic_5view, where a box spanning two people agreed better.)
    * depth order: where another detection's own body is nearer the camera by `behind_m` than the pair's
      body, this detection's joints inside that detection's box may be hidden behind it: the pair's
      reprojection error in this view is the lower of the error over all its joints and over the others
      (when `min_common` are left), so keypoints a detector put on the occluder do not make a true pair
      look wrong. A box is coarser than a body: a person standing behind another is often inside the
      nearer one's box and still fully seen, so leaving the box's joints out never raises a pair's cost
      (on panoptic_5view that made 9 true pairs fitting at 0.02-0.05 inf or dearer).
    """
    cost = np.array(result.cost, dtype=float)
    M, N = cost.shape
    if not config.enabled or result.mode != "calibrated" or M == 0 or N == 0:
        return cost
    finite = np.isfinite(cost)
    sides = ((cam_a, people_a, 0), (cam_b, people_b, 1))
    own: list[list[tuple[float, np.ndarray] | None]] = [[], []]  # per view and detection: (cost, pelvis)
    for _, people, side in sides:
        for d in range(len(people)):
            line = cost[d] if side == 0 else cost[:, d]
            ok = np.isfinite(line)
            if not ok.any():
                own[side].append(None)
                continue
            k = int(np.flatnonzero(ok)[np.argmin(line[ok])])
            rest = np.sort(line[ok])[1:2]
            if line[k] > config.own_max_cost or (len(rest) and rest[0] < line[k] + config.own_margin):
                own[side].append(None)  # no trusted body of its own
                continue
            pair = result.pair(d, k) if side == 0 else result.pair(k, d)
            assert pair is not None
            own[side].append((float(line[k]), _pelvis(pair.joints_a if side == 0 else pair.joints_b)))
    out = cost.copy()
    for i in range(M):
        for j in range(N):
            pair = result.pair(i, j)
            if not finite[i, j] or pair is None:
                continue
            errors = list(pair.reproj_norm)
            for cam, people, side in sides:
                d = (i, j)[side]
                # each view's own body: they differ by the person's move where the pair fit allows one
                body = _pelvis(pair.joints_a if side == 0 else pair.joints_b)
                person = people[d]
                depth = float(cam.to_camera(body[None])[0, 2])
                hidden = np.zeros(skeleton.NUM_JOINTS, bool)
                for other in range(len(people)):
                    mine = own[side][other]
                    if other == d or mine is None:
                        continue
                    if np.linalg.norm(mine[1] - body) < config.same_person_m and mine[0] < cost[i, j]:
                        out[i, j] = np.inf
                    elif float(cam.to_camera(mine[1][None])[0, 2]) < depth - config.behind_m:
                        box = people[other].box
                        gx, gy = config.box_margin * box.width, config.box_margin * box.height
                        xy = person.xy()
                        hidden |= ((xy[:, 0] > box.x0 - gx) & (xy[:, 0] < box.x1 + gx)
                                   & (xy[:, 1] > box.y0 - gy) & (xy[:, 1] < box.y1 + gy))
                if hidden.any() and np.isfinite(out[i, j]):
                    keep = (person.conf() > 0) & ~hidden
                    joints = pair.joints_a if side == 0 else pair.joints_b
                    if keep.sum() >= min_common:
                        errors[side] = min(errors[side], _view_error(cam, joints, person, keep, cap))
            if np.isfinite(out[i, j]):
                out[i, j] = cost[i, j] + 0.5 * (errors[0] + errors[1]) - 0.5 * sum(pair.reproj_norm)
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


def _shifted(p: PersonKeypoints, d: np.ndarray) -> PersonKeypoints:
    """The detection moved by `d` pixels, box and keypoints (where a moving track is expected next)."""
    b = p.box
    box = b.model_copy(update={"x0": b.x0 + d[0], "y0": b.y0 + d[1], "x1": b.x1 + d[0], "y1": b.y1 + d[1]})
    seen = (p.conf() > 0)[:, None]  # unseen joints stay at 0, as PersonKeypoints keeps them
    return p.model_copy(update={"box": box, "joints": np.where(seen, p.xy() + d, p.xy()).tolist()})


def track_shot(frames: Sequence[Sequence[PersonKeypoints]], config: TrackerConfig | None = None) -> list[list[int]]:
    """Track ids (0, 1, ... within the shot) for every detection of every frame of one shot; with
    `config.velocity`, each track's last detection is first moved on by that share of its last velocity."""
    cfg = config or TrackerConfig()
    ids: list[list[int]] = []
    last: dict[int, tuple[int, PersonKeypoints]] = {}  # track -> (frame index, detection)
    vel: dict[int, np.ndarray] = {}
    next_id = 0
    for f, people in enumerate(frames):
        live = [t for t, (seen, _) in last.items() if f - seen <= cfg.max_gap + 1]
        frame_ids = [-1] * len(people)
        if live and people:
            sim = np.zeros((len(people), len(live)))
            expected = {t: _shifted(q, cfg.velocity * vel[t] * (f - seen)) if cfg.velocity > 0 and t in vel else q
                        for t in live for seen, q in [last[t]]}  # each track's last detection, moved on once
            for a, p in enumerate(people):
                for b, t in enumerate(live):
                    q = expected[t]
                    sim[a, b] = (1 - cfg.keypoint_weight) * p.box.iou(q.box) + cfg.keypoint_weight * keypoint_similarity(p, q, cfg.oks_kappa)
            for m in match(1.0 - sim, 1.0 - cfg.min_similarity):
                frame_ids[m.i] = live[m.j]
        for a, p in enumerate(people):
            if frame_ids[a] < 0:
                frame_ids[a] = next_id
                next_id += 1
            elif frame_ids[a] in last:
                seen, q = last[frame_ids[a]]
                vel[frame_ids[a]] = (p.box.centre - q.box.centre) / (f - seen)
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
