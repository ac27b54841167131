"""Who is who: tracks within each shot, candidate pairs fitted and matched at each shot change
(multi-shot fitting, Hungarian matching with a no-match threshold), and one id per person over the
episode (reid.py holds the matching and tracking algorithms)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from services.humans import reid, skeleton
from services.humans.body.interface import BodyModel
from services.humans.cameras import Camera
from services.humans.config import HumansStageConfig, TrackerConfig
from services.humans.fit.multishot import MultiShotResult, fit_shot_change
from services.humans.fit.structure import StructureTerm
from services.humans.fit.support import SupportSurfaces
from shared.contracts.cameras import CameraFrame
from shared.contracts.keypoints import PersonKeypoints
from shared.stage_context import StageContext, raise_if_cancelled

Local = dict[tuple[int, int], tuple[int, int]]  # (frame, detection) -> (segment, track within the segment)


@dataclasses.dataclass
class ShotChangeFit:
    segment: int  # the change is between segment and segment + 1
    frame_a: int
    frame_b: int
    result: MultiShotResult
    matches: list[reid.Match]


def shot_segments(frames: Sequence[CameraFrame]) -> list[list[int]]:
    """Runs of consecutive frames with the same shot id (indices into `frames`)."""
    segments: list[list[int]] = []
    for k, frame in enumerate(frames):
        if segments and frames[segments[-1][-1]].shot == frame.shot:
            segments[-1].append(k)
        else:
            segments.append([k])
    return segments


def track_within_segments(segments: list[list[int]], people: list[list[PersonKeypoints]], tracker: TrackerConfig) -> Local:
    """(frame, detection) -> (segment, track within the segment)."""
    local: dict[tuple[int, int], tuple[int, int]] = {}
    for s, seg in enumerate(segments):
        ids = reid.track_shot([people[k] for k in seg], tracker)
        for k, frame_ids in zip(seg, ids):
            for d, t in enumerate(frame_ids):
                local[(k, d)] = (s, t)
    return local


def pelvis_velocities(people: list[list[PersonKeypoints]], local: Local, times: np.ndarray, k: int, other: int) -> np.ndarray:
    """[n,2] each detection of frame k: its pelvis's image velocity (px/s, forward in time) between it and its own
    track's detection in frame `other` of the same shot; nan where the track is not there or either pelvis (both
    hips) is not seen."""
    def pelvis(p: PersonKeypoints) -> np.ndarray | None:
        hips = list(skeleton.HIPS)
        return p.xy()[hips].mean(0) if (p.conf()[hips] > 0).all() else None

    dt = float(times[other] - times[k])
    there = {local[(other, d)]: p for d, p in enumerate(people[other])}
    out = np.full((len(people[k]), 2), np.nan)
    for d, p in enumerate(people[k]):
        q = there.get(local[(k, d)])
        a, b = pelvis(p), None if q is None else pelvis(q)
        if a is not None and b is not None and dt != 0:
            out[d] = (b - a) / dt
    return out


def fit_shot_changes(model: BodyModel, conf: HumansStageConfig, segments: list[list[int]], people: list[list[PersonKeypoints]],
                  cams: list[Camera], ctx: StageContext, calibrated: Sequence[bool] | None = None,
                  structure: StructureTerm | None = None, local: Local | None = None,
                  times: np.ndarray | None = None, support: SupportSurfaces | None = None) -> list[ShotChangeFit]:
    """The fitted and matched shot changes; one where either frame is uncalibrated (`calibrated[k]` False) is
    left out: without both cameras there is no evidence to link the shots' people. `structure`: the set's
    E_structure for the calibrated fits; `local` (the tracks within shots) and `times` (each frame's, s) give each
    detection's within-shot velocity for `multishot.glob_displacement`; `support` (the set's floor and seats) judges
    each pair's standing and seated fits (`multishot.seated_scene_band`)."""
    changes = []
    total = max(len(segments) - 1, 1)
    moving = conf.multishot.glob_displacement and local is not None and times is not None
    for s in range(len(segments) - 1):
        raise_if_cancelled(ctx)
        ka, kb = segments[s][-1], segments[s + 1][0]
        if calibrated is not None and not (calibrated[ka] and calibrated[kb]):
            continue
        ctx.progress(s / total, f"shot change {s + 1}/{total}: {len(people[ka])} x {len(people[kb])} candidate pairs")
        tracks = {}
        if moving:
            sa, sb = segments[s], segments[s + 1]
            tracks = {"velocities_a": pelvis_velocities(people, local, times, ka, sa[-2]) if len(sa) > 1 else None,
                      "velocities_b": pelvis_velocities(people, local, times, kb, sb[1]) if len(sb) > 1 else None,
                      "dt_s": float(times[kb] - times[ka])}
        res = fit_shot_change(model, cams[ka], people[ka], cams[kb], people[kb], conf.multishot, structure, **tracks,
                              support=support)
        # The matched cost (and the one reid.json stores) is occlusion-aware: one detection per 3D person
        # and view, joints hidden behind a nearer person left out (reid.occlusion_aware_cost).
        res = dataclasses.replace(res, cost=reid.occlusion_aware_cost(
            res, cams[ka], people[ka], cams[kb], people[kb], conf.multishot.occlusion, conf.multishot.reproj_cap,
            conf.multishot.min_common_joints))
        changes.append(ShotChangeFit(s, ka, kb, res, reid.match(res.cost, conf.no_match_threshold)))
    return changes


@dataclasses.dataclass(frozen=True)
class ShotChangeMatches:
    """The matches of one shot change (segment -> segment + 1) between detections of frame_a and frame_b."""

    segment: int
    frame_a: int
    frame_b: int
    matches: list[reid.Match]


def person_ids(changes: Sequence[ShotChangeFit | ShotChangeMatches], local: Local) -> dict[tuple[int, int], int]:
    """(segment, track) -> person id over the episode: tracks matched at a shot change are one person."""
    links = [reid.ShotChangeLink(str(ch.segment), str(ch.segment + 1),
                                 tuple((local[(ch.frame_a, m.i)][1], local[(ch.frame_b, m.j)][1]) for m in ch.matches))
             for ch in changes]
    shot_tracks: dict[str, set[int]] = {}
    for s, t in local.values():
        shot_tracks.setdefault(str(s), set()).add(t)
    merged = reid.assign_identities(shot_tracks, links)
    return {(s, t): merged[(str(s), t)] for s, t in local.values()}


def track_shapes(changes: list[ShotChangeFit], local: dict, identity: dict, times: np.ndarray) -> dict[int, list[tuple[float, torch.Tensor, float]]]:
    """Per person id: (time of the shot change, shape [S], height) of every change where it was matched."""
    shapes: dict[int, list[tuple[float, torch.Tensor, float]]] = {}
    for ch in changes:
        t = 0.5 * (times[ch.frame_a] + times[ch.frame_b])
        for m in ch.matches:
            pair = ch.result.pair(m.i, m.j)
            pid = identity[local[(ch.frame_a, m.i)]]
            shapes.setdefault(pid, []).append((t, pair.params_a.shape[0].clone(), pair.height_m))
    return shapes


def nearest_shape(entries: list[tuple[float, torch.Tensor, float]] | None, t: float) -> torch.Tensor | None:
    if not entries:
        return None
    return min(entries, key=lambda e: abs(e[0] - t))[1]
