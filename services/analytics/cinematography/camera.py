"""Per-frame camera figures: field of view, 35 mm equivalent focal, height and tilt over the floor, and the
camera's movement between two frames (pan, tilt, zoom)."""

from __future__ import annotations

import numpy as np

from services.humans.cameras import Camera
from services.analytics.config import MovementConfig
from shared.contracts.analytics import Movement
from shared.geometry.conventions import floor_axes


def fov_deg(camera: Camera) -> tuple[float, float]:
    """(horizontal, vertical) field of view in degrees of a pinhole camera (principal point at the centre)."""
    K = camera.K
    return (float(np.degrees(2 * np.arctan2(camera.width / 2, K[0, 0]))),
            float(np.degrees(2 * np.arctan2(camera.height / 2, K[1, 1]))))


def focal_35mm(camera: Camera, sensor_diagonal_mm: float = 43.27) -> float:
    """The focal (mm) giving the same diagonal field of view on a 36 x 24 mm frame."""
    return float(camera.K[0, 0] * sensor_diagonal_mm / np.hypot(camera.width, camera.height))


def forward(camera: Camera) -> np.ndarray:
    """The optical axis in world coordinates (OpenCV: the camera's +z)."""
    return camera.R[2]


def tilt_deg(camera: Camera, up: np.ndarray) -> float:
    """Elevation of the optical axis above the horizon (negative: looking down)."""
    return float(np.degrees(np.arcsin(np.clip(forward(camera) @ up, -1.0, 1.0))))


def height_over_floor(camera: Camera, up: np.ndarray, floor: float) -> float:
    return float(camera.center @ up - floor)


def azimuth_deg(direction: np.ndarray, up: np.ndarray) -> float:
    """The direction's angle about `up` in the floor plane (zero along floor_axes' e1)."""
    e1, e2 = floor_axes(up)
    return float(np.degrees(np.arctan2(direction @ e2, direction @ e1)))


def camera_motion(a: Camera, b: Camera, up: np.ndarray) -> tuple[float, float, float]:
    """(pan, tilt, zoom ratio) from a to b: change of the optical axis' azimuth and elevation in degrees, and the
    ratio of the focals."""
    pan = (azimuth_deg(forward(b), up) - azimuth_deg(forward(a), up) + 180.0) % 360.0 - 180.0
    return pan, tilt_deg(b, up) - tilt_deg(a, up), float(b.K[0, 0] / a.K[0, 0])


def movement_classes(pan: float, tilt: float, zoom: float, pan_limit: float, tilt_limit: float,
                     zoom_limit: float) -> list[Movement]:
    found: list[Movement] = []
    if abs(pan) >= pan_limit:
        found.append("pan")
    if abs(tilt) >= tilt_limit:
        found.append("tilt")
    if abs(zoom - 1.0) >= zoom_limit:
        found.append("zoom")
    return found or ["static"]


def frame_movement(a: Camera, b: Camera, up: np.ndarray, conf: MovementConfig) -> list[Movement]:
    return movement_classes(*camera_motion(a, b, up), conf.pan_deg, conf.tilt_deg, conf.zoom_ratio)
