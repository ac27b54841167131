"""What the analytics stage reads, made ready: each frame's camera (the one its people were fitted in), the
world's unit, and the floor (up and height)."""

from __future__ import annotations

import dataclasses

import numpy as np

from services.humans import skeleton
from services.humans.cameras import Camera
from services.humans.fit.support import cameras_up, from_points
from shared.contracts.analytics import Units
from shared.contracts.cameras import CameraFrame
from shared.contracts.humans import FrameHumans, HumansFile
from shared.errors import InputError

FEET = list(skeleton.FEET)


def frame_camera(camera: CameraFrame, humans: FrameHumans) -> Camera:
    """The frame's registered camera; without one, the intrinsics its fits used in their own camera frame."""
    if humans.calibrated:
        return Camera.from_frame(camera)
    if camera.intrinsics is not None:
        return Camera.intrinsics_only(camera.K(), camera.width, camera.height, camera.image_name)
    if humans.focal_px is None:
        raise InputError(f"frame {camera.image_name} has neither a registered camera nor the focal its fits used")
    K = np.array([[humans.focal_px, 0.0, camera.width / 2], [0.0, humans.focal_px, camera.height / 2], [0, 0, 1.0]])
    return Camera.intrinsics_only(K, camera.width, camera.height, camera.image_name)


def world_units(humans: HumansFile) -> tuple[Units, float | None]:
    """("m", metres per unit) where humans.json measured or was given the world's scale, else ("world", None)."""
    scale = humans.world_scale
    if scale is None or scale.source == "assumed":
        return "world", None
    return "m", scale.metres_per_unit


@dataclasses.dataclass(frozen=True)
class Floor:
    up: np.ndarray  # [3] unit, world
    height: float | None  # along `up`; None when nothing showed it
    source: str | None  # "sfm_points" | "people_feet" | None


def find_floor(cameras: list[Camera], humans: HumansFile, points: np.ndarray | None) -> Floor:
    """The floor plane of the SfM points under the cameras when there is one; else the 5th percentile of the
    calibrated fits' lowest foot joints along the up of level cameras (perpendicular to their right axes)."""
    if not cameras:
        return Floor(np.array([0.0, 0.0, 1.0]), None, None)
    up = cameras_up(cameras)
    if points is not None and len(points):
        surfaces = from_points(points, up, cameras=cameras)
        if surfaces is not None:
            return Floor(surfaces.up, surfaces.floor, "sfm_points")
    feet = [np.asarray(p.joints_world)[FEET] @ up for f in humans.frames if f.calibrated for p in f.people]
    if not feet:
        return Floor(up, None, None)
    return Floor(up, float(np.percentile([x.min() for x in feet], 5)), "people_feet")
