"""Gaze over an episode: a ray per fitted person per frame with its target, the rays of each cut's last frame
followed into the next shot's first frame, and per shot who looks at whom for how long."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from services.analytics.config import GazeConfig
from services.analytics.gaze.head_pose import gaze_rays
from services.analytics.gaze.targets import Candidate, Candidates, choose_target, set_hits
from services.humans.body.anny import AnnyBody
from services.humans.cameras import Camera
from shared.contracts.analytics import CrossShotGaze, FrameGaze, GazeFile, GazeTarget, LooksAt, PersonGaze, Units
from shared.contracts.humans import FrameHumans, HumansFile
from shared.geometry.density_grid import DensityGrid


def _vec(v: np.ndarray) -> tuple[float, float, float]:
    return tuple(float(x) for x in v)  # type: ignore[return-value]


def _candidates(frame: FrameHumans, origins: np.ndarray) -> list[Candidate]:
    return [Candidate(p.track_id, origins[i], np.asarray(p.joints_world)) for i, p in enumerate(frame.people)]


class OffscreenPeople:
    """People not in a frame but seen near it in time: each track's fit in the calibrated frame nearest in time
    within `window` (seconds where every frame has a time stamp, else frames). A sitcom cuts between the people of a
    conversation, so the one looked at is often in the reverse shot, not in this frame."""

    def __init__(self, humans: HumansFile, origins: list[np.ndarray], window_s: float, window_frames: int) -> None:
        timed = all(f.time_s is not None for f in humans.frames)
        self.clock = np.array([f.time_s if timed else i for i, f in enumerate(humans.frames)], dtype=float)
        self.window = window_s if timed else float(window_frames)
        self.humans, self.origins = humans, origins
        seen: dict[int, list[tuple[int, int]]] = {}  # track -> (frame index, person index)
        for i, f in enumerate(humans.frames):
            if f.calibrated:
                for k, p in enumerate(f.people):
                    seen.setdefault(p.track_id, []).append((i, k))
        # track -> (frame indices, person indices, times): arrays, so each look-up is one vectorised nearest time
        self.seen = {t: (np.array([i for i, _ in w]), np.array([k for _, k in w]), self.clock[[i for i, _ in w]])
                     for t, w in seen.items()}

    def near(self, i: int) -> list[Candidate]:
        if self.window <= 0 or not self.humans.frames[i].calibrated:
            return []
        here = {p.track_id for p in self.humans.frames[i].people}
        out = []
        for track, (frames, persons, times) in self.seen.items():
            if track in here:
                continue
            best = int(np.argmin(np.abs(times - self.clock[i])))
            if abs(times[best] - self.clock[i]) <= self.window:
                j, k = int(frames[best]), int(persons[best])
                out.append(Candidate(track, self.origins[j][k], np.asarray(self.humans.frames[j].people[k].joints_world),
                                     self.humans.frames[j].image_name))
        return out


def episode_gaze(humans: HumansFile, cameras: Sequence[Camera], body: AnnyBody, grid: DensityGrid | None,
                 conf: GazeConfig, units: Units, metres_per_unit: float | None) -> GazeFile:
    """`cameras[i]` is the camera of `humans.frames[i]` (analytics.inputs.frame_camera)."""
    fits = [p for f in humans.frames for p in f.people]
    fit_cameras = [c for f, c in zip(humans.frames, cameras) for _ in f.people]
    origins, directions, confidence, sources, _ = gaze_rays(body, fits, fit_cameras, conf)
    set_distance = np.full(len(fits), np.inf)
    calibrated = np.array([f.calibrated for f in humans.frames for _ in f.people], dtype=bool)
    if grid is not None and calibrated.any():  # an uncalibrated frame's rays are in its own camera frame
        set_distance[calibrated] = set_hits(grid, origins[calibrated], directions[calibrated], conf.set_opacity)
    frames, start = [], 0
    rays: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # image -> (origins, directions, set distances)
    bounds = np.cumsum([0] + [len(f.people) for f in humans.frames])
    offscreen = OffscreenPeople(humans, [origins[a:b] for a, b in zip(bounds[:-1], bounds[1:])],
                                conf.offscreen_window_s, conf.offscreen_window_frames)
    for index, (frame, camera) in enumerate(zip(humans.frames, cameras)):
        n = len(frame.people)
        o, d, s = origins[start:start + n], directions[start:start + n], set_distance[start:start + n]
        rays[frame.image_name] = (o, d, s)
        people = Candidates.of(_candidates(frame, o) + offscreen.near(index))
        out = []
        for i, fit in enumerate(frame.people):
            target = choose_target(o[i], d[i], people, s[i], conf, fit.track_id)
            d_cam = camera.R @ d[i]
            out.append(PersonGaze(track_id=fit.track_id, detection=fit.detection, origin=_vec(o[i]),
                                  direction=_vec(d[i]), direction_camera=_vec(d_cam),
                                  confidence=float(confidence[start + i]), source=sources[start + i],
                                  face_towards_camera=bool(d_cam[2] < 0), target=target))
        frames.append(FrameGaze(image_name=frame.image_name, shot=frame.shot, time_s=frame.time_s,
                                calibrated=frame.calibrated, people=out))
        start += n
    return GazeFile(units=units, metres_per_unit=metres_per_unit, set_targets=grid is not None, frames=frames,
                    shot_changes=across_cuts(humans, cameras, rays, conf))


def across_cuts(humans: HumansFile, cameras: Sequence[Camera],
                rays: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], conf: GazeConfig) -> list[CrossShotGaze]:
    """At each cut between calibrated frames (consecutive frames of different shots), each ray of the last frame
    before it met against the people of the first frame after it, and projected into that frame's camera."""
    out = []
    for i in range(len(humans.frames) - 1):
        a, b = humans.frames[i], humans.frames[i + 1]
        if a.shot == b.shot or not (a.calibrated and b.calibrated):
            continue
        cam_b = cameras[i + 1]
        people_b = Candidates.of(_candidates(b, rays[b.image_name][0]))
        o, d, s = rays[a.image_name]
        for k, fit in enumerate(a.people):
            target = choose_target(o[k], d[k], people_b, s[k], conf, fit.track_id)
            pixel, inside = None, False
            if target.point is not None:
                point = np.asarray(target.point)
                if cam_b.to_camera(point[None])[0, 2] > 1e-6:
                    uv = cam_b.project(point[None])[0]
                    pixel = (float(uv[0]), float(uv[1]))
                    inside = bool(0 <= uv[0] < cam_b.width and 0 <= uv[1] < cam_b.height)
            out.append(CrossShotGaze(frame_a=a.image_name, frame_b=b.image_name, track_id=fit.track_id,
                                     lands_on_track=target.track_id if target.kind == "person" else None,
                                     pixel_b=pixel, in_image_b=inside))
    return out


def frame_seconds(humans: HumansFile) -> float | None:
    """The episode's frame duration: the median step between time stamps (None without them)."""
    times = [f.time_s for f in humans.frames]
    if len(times) < 2 or any(t is None for t in times):
        return None
    steps = np.diff(np.asarray(times, dtype=float))
    steps = steps[steps > 0]
    return float(np.median(steps)) if len(steps) else None


def looks_at_table(gaze: GazeFile, seconds_per_frame: float | None) -> list[LooksAt]:
    """Per shot, in order of first appearance: one row per (looker, target) with its frame count and duration."""
    counts: Counter = Counter()
    for frame in gaze.frames:
        for p in frame.people:
            t: GazeTarget = p.target
            counts[(frame.shot, p.track_id, t.kind, t.track_id)] += 1
    return [LooksAt(shot=shot, track_id=track, target=kind, target_track_id=target, frames=n,
                    seconds=None if seconds_per_frame is None else n * seconds_per_frame)
            for (shot, track, kind, target), n in counts.items()]
