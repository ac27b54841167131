"""Cinematography over an episode: figures per frame, statistics per shot, and the episode's histograms, screen
time and the positions the plots draw."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence

import numpy as np

from services.analytics.cinematography.camera import (camera_motion, focal_35mm, forward, fov_deg,
                                                      frame_movement, height_over_floor, movement_classes, tilt_deg)
from services.analytics.cinematography.shot_scale import HIPS, shot_scale
from services.analytics.config import AnalyticsConfig
from services.analytics.inputs import Floor
from services.humans.cameras import Camera
from shared.contracts.analytics import (SHOT_SCALES, CameraPlacement, EpisodeAnalytics, FrameCinematography,
                                        Histogram, PersonFraming, ShotLengthStats, ShotStats, TrackScreenTime)
from shared.contracts.humans import FrameHumans, HumansFile
from shared.geometry.conventions import floor_axes
from services.humans.identity import shot_segments


def frame_figures(frame: FrameHumans, camera: Camera, floor: Floor, to_units: float, conf: AnalyticsConfig
                  ) -> FrameCinematography:
    """`to_units` turns world distances into the document's units (metres per unit, or 1)."""
    h, v = fov_deg(camera)
    people = []
    for p in frame.people:
        joints = np.asarray(p.joints_world)
        scale, visible, framed = shot_scale(joints, camera, conf.shot_scale)
        distance = float(np.linalg.norm(joints[HIPS].mean(0) - camera.center)) * to_units
        people.append(PersonFraming(track_id=p.track_id, distance=distance, visible_fraction=visible,
                                    frame_fraction=framed, shot_scale=scale))
    closest = min(people, key=lambda q: q.distance) if people else None
    placed = frame.calibrated and floor.height is not None
    return FrameCinematography(
        image_name=frame.image_name, shot=frame.shot, calibrated=frame.calibrated, fov_h_deg=h, fov_v_deg=v,
        focal_35mm=focal_35mm(camera, conf.sensor_diagonal_mm),
        camera_height=height_over_floor(camera, floor.up, floor.height) * to_units if placed else None,
        tilt_deg=tilt_deg(camera, floor.up) if frame.calibrated else None,
        people=people, shot_scale=closest.shot_scale if closest else None)


def cinematography(humans: HumansFile, cameras: Sequence[Camera], floor: Floor, to_units: float,
                   seconds_per_frame: float | None, conf: AnalyticsConfig
                   ) -> tuple[list[FrameCinematography], list[ShotStats], EpisodeAnalytics]:
    frames = [frame_figures(f, c, floor, to_units, conf) for f, c in zip(humans.frames, cameras)]
    shots = []
    mc = conf.movement
    for run in shot_segments(humans.frames):  # FrameHumans carry `shot` as cameras.json's frames do
        calibrated = [i for i in run if humans.frames[i].calibrated]
        for prev, cur in zip(calibrated, calibrated[1:]):
            frames[cur].movement = frame_movement(cameras[prev], cameras[cur], floor.up, mc)
        if len(calibrated) >= 2:
            pan, tilt, zoom = camera_motion(cameras[calibrated[0]], cameras[calibrated[-1]], floor.up)
        else:
            pan, tilt, zoom = 0.0, 0.0, 1.0
        scales = Counter(frames[i].shot_scale for i in run if frames[i].shot_scale is not None)
        shots.append(ShotStats(
            shot=humans.frames[run[0]].shot, first_frame=humans.frames[run[0]].image_name, frames=len(run),
            seconds=None if seconds_per_frame is None else len(run) * seconds_per_frame,
            shot_scale=scales.most_common(1)[0][0] if scales else None,
            movement=movement_classes(pan, tilt, zoom, mc.shot_pan_deg, mc.shot_tilt_deg, mc.shot_zoom_ratio),
            pan_deg=pan, tilt_deg=tilt, zoom_ratio=zoom))
    return frames, shots, episode_statistics(humans, cameras, frames, shots, floor, seconds_per_frame, conf)


def episode_statistics(humans: HumansFile, cameras: Sequence[Camera], frames: list[FrameCinematography],
                       shots: list[ShotStats], floor: Floor, seconds_per_frame: float | None, conf: AnalyticsConfig
                       ) -> EpisodeAnalytics:
    fovs = np.array([f.fov_h_deg for f in frames])
    top = max(conf.fov_bin_deg, np.ceil(fovs.max() / conf.fov_bin_deg) * conf.fov_bin_deg) if len(fovs) else 180.0
    counts, edges = np.histogram(fovs, bins=np.arange(0.0, top + conf.fov_bin_deg / 2, conf.fov_bin_deg))
    scale_counts = Counter(f.shot_scale for f in frames if f.shot_scale is not None)
    track_frames = Counter(p.track_id for f in humans.frames for p in f.people)
    timed = seconds_per_frame is not None
    lengths = np.array([s.seconds if timed else s.frames for s in shots], dtype=float)
    e1, e2 = floor_axes(floor.up)
    placements = [CameraPlacement(image_name=f.image_name, shot=f.shot, position=tuple(float(x) for x in c.center),
                                  forward=tuple(float(x) for x in forward(c)))
                  for f, c in zip(humans.frames, cameras) if f.calibrated]
    pelvises = [np.asarray(p.joints_world)[HIPS].mean(0) for f in humans.frames if f.calibrated for p in f.people]
    return EpisodeAnalytics(
        fov_histogram=Histogram(edges=edges.tolist(), counts=counts.tolist()),
        shot_scale_counts={s: scale_counts.get(s, 0) for s in SHOT_SCALES},
        shot_lengths=ShotLengthStats(shots=len(shots), unit="s" if timed else "frames",
                                     mean=float(lengths.mean()) if len(lengths) else 0.0,
                                     median=float(np.median(lengths)) if len(lengths) else 0.0,
                                     min=float(lengths.min()) if len(lengths) else 0.0,
                                     max=float(lengths.max()) if len(lengths) else 0.0),
        screen_time=[TrackScreenTime(track_id=t, frames=n, seconds=n * seconds_per_frame if timed else None)
                     for t, n in sorted(track_frames.items())],
        cameras=placements,
        people_floor_points=[(float(p @ e1), float(p @ e2)) for p in pelvises])
