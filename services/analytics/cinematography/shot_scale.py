"""Shot scale (ECU ... ELS) of a person in a frame, from how much of their body the image holds and how large a
whole body is at their distance. The thresholds are `ShotScaleThresholds` (services/analytics/config.py).

The body's axis runs from the crown (above the eyes by `crown_above_eyes` of the eyes-to-soles length) to the soles
(the heels' midpoint). The visible fraction is the share of that axis inside the image and in front of the camera;
the frame fraction is the axis' length over the height of the frame at the pelvis' depth (length * fy / (H * z)):
it falls as the camera moves away or widens, and tells a long shot from an extreme long shot."""

from __future__ import annotations

import numpy as np

from services.analytics.config import ShotScaleThresholds
from services.humans import skeleton
from services.humans.cameras import Camera
from shared.contracts.analytics import ShotScale

EYES = list(skeleton.joints("left_eye", "right_eye"))
HEELS = list(skeleton.joints("left_heel", "right_heel"))
HIPS = list(skeleton.HIPS)
AXIS_SAMPLES = 101


def body_framing(joints_world: np.ndarray, camera: Camera, conf: ShotScaleThresholds) -> tuple[float, float]:
    """(visible fraction in [0, 1], frame fraction) of a body's 23 joints in `camera`."""
    joints = np.asarray(joints_world, float)
    eyes, soles = joints[EYES].mean(0), joints[HEELS].mean(0)
    crown = eyes + conf.crown_above_eyes * (eyes - soles)
    s = np.linspace(0.0, 1.0, AXIS_SAMPLES)[:, None]
    axis = crown + s * (soles - crown)
    z = camera.to_camera(axis)[:, 2]
    u, v = camera.project(axis).T
    inside = (z > 1e-6) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    depth = float(camera.to_camera(joints[HIPS].mean(0)[None])[0, 2])
    length = float(np.linalg.norm(soles - crown))
    frame = length * camera.K[1, 1] / (camera.height * depth) if depth > 1e-6 else 0.0
    return float(inside.mean()), float(frame)


def classify(visible_fraction: float, frame_fraction: float, conf: ShotScaleThresholds) -> ShotScale:
    for limit, name in ((conf.ecu, "ECU"), (conf.cu, "CU"), (conf.mcu, "MCU"), (conf.ms, "MS"), (conf.mls, "MLS")):
        if visible_fraction < limit:
            return name  # type: ignore[return-value]
    return "LS" if frame_fraction >= conf.els_frame_fraction else "ELS"


def shot_scale(joints_world: np.ndarray, camera: Camera, conf: ShotScaleThresholds) -> tuple[ShotScale, float, float]:
    """(class, visible fraction, frame fraction)."""
    visible, frame = body_framing(joints_world, camera, conf)
    return classify(visible, frame, conf), visible, frame
