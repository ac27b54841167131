"""Cinematography figures with known answers: field of view and 35 mm focal of a given lens, camera height and
tilt, pan / tilt / zoom between frames, and shot-scale classes that follow the camera's distance."""

from __future__ import annotations

import numpy as np
import pytest

from services.analytics.cinematography.camera import (
    focal_35mm,
    fov_deg,
    frame_movement,
    height_over_floor,
    tilt_deg,
)
from services.analytics.cinematography.shot_scale import shot_scale
from services.analytics.config import MovementConfig, ShotScaleThresholds
from services.humans.cameras import Camera
from shared.contracts.analytics import SHOT_SCALES
from tests.analytics.scenes import HEIGHT, WIDTH, camera_frame, standing

UP = np.array([0.0, 0.0, 1.0])


def cam(eye, target, focal=300.0) -> Camera:
    return Camera.from_frame(camera_frame("f", eye, target, focal=focal))


def test_field_of_view_and_35mm_focal_of_a_known_lens():
    c = cam([0, -3, 1.5], [0, 0, 1.5], focal=WIDTH / 2)
    h, v = fov_deg(c)
    assert h == pytest.approx(90.0) and v == pytest.approx(np.degrees(2 * np.arctan(HEIGHT / WIDTH)))
    diagonal = Camera.from_frame(camera_frame("f", [0, -3, 1.5], [0, 0, 1.5], focal=float(np.hypot(WIDTH, HEIGHT))))
    assert focal_35mm(diagonal) == pytest.approx(43.27)


def test_camera_height_and_tilt_over_the_floor():
    c = cam([0, -3, 1.5], [0, 0, 1.5 - 3 * np.tan(np.radians(10))])
    assert height_over_floor(c, UP, 0.2) == pytest.approx(1.3)
    assert tilt_deg(c, UP) == pytest.approx(-10.0, abs=1e-6)


def test_pan_tilt_zoom_and_static_between_frames():
    conf = MovementConfig()
    a = cam([0, -3, 1.5], [0, 0, 1.5])
    panned = cam([0, -3, 1.5], [3 * np.tan(np.radians(3)), 0, 1.5])
    tilted = cam([0, -3, 1.5], [0, 0, 1.5 + 3 * np.tan(np.radians(3))])
    zoomed = cam([0, -3, 1.5], [0, 0, 1.5], focal=330.0)
    assert frame_movement(a, a, UP, conf) == ["static"]
    assert frame_movement(a, panned, UP, conf) == ["pan"]
    assert frame_movement(a, tilted, UP, conf) == ["tilt"]
    assert frame_movement(a, zoomed, UP, conf) == ["zoom"]


def test_shot_scale_classes_follow_the_camera_s_distance(cast, actors):
    person = standing(cast, actors[1], 0.0, 0.0, None, yaw=np.pi)  # faces +y, towards the camera
    conf = ShotScaleThresholds()
    eyes = person.head
    classes = []
    for distance in (0.25, 0.6, 1.0, 1.4, 2.0, 2.8, 5.0, 14.0):
        # the camera at eye height, aimed level at the eyes: a closer camera shows less of the body
        c = cam([0.0, distance, eyes[2]], [0.0, 0.0, eyes[2]])
        classes.append(shot_scale(person.joints, c, conf)[0])
    ranks = [SHOT_SCALES.index(s) for s in classes]
    assert ranks == sorted(ranks), classes
    assert classes[0] in ("ECU", "CU") and classes[-1] == "ELS" and "MS" in classes and "LS" in classes


def test_level_cameras_give_the_true_up_whatever_their_pitch():
    from shared.geometry.conventions import (
        camera_up,
        level_camera_up,
        look_at,
        mean_camera_up,
    )

    c2ws = np.array([look_at(np.array([0.0, -4.0, 2.0]), np.array([x, 0.0, 0.5])) for x in (-2.0, 0.0, 3.0)])
    assert np.degrees(np.arccos(mean_camera_up(c2ws) @ UP)) > 10  # every camera looks down
    assert np.allclose(level_camera_up(c2ws), UP, atol=1e-9)
    one_way = c2ws[[1, 1]]
    assert level_camera_up(one_way) is None
    assert np.allclose(camera_up(one_way), mean_camera_up(one_way))  # facing one way: pitch is not observable
    # two cameras are enough where they face 23 deg or more apart (review: the up came out horizontal with two)
    assert np.allclose(level_camera_up(c2ws[[0, 2]]), UP, atol=1e-9)
    assert np.allclose(camera_up(c2ws[[0, 2]]), UP, atol=1e-9)
    # two cameras facing each other: the right axes cancel; the mean up, not NaN
    facing = np.array([look_at(np.array([0.0, -4.0, 2.0]), np.array([0.0, 0.0, 0.5])),
                       look_at(np.array([0.0, 4.0, 2.0]), np.array([0.0, 0.0, 0.5]))])
    assert level_camera_up(facing) is None and np.allclose(camera_up(facing), mean_camera_up(facing))


def test_the_floor_axes_are_horizontal_and_right_handed_with_up():
    """One helper for the floor's horizontal axes (shared.geometry.conventions.floor_axes), which the humans stage's
    support grid uses too: with z up they are x and y."""
    from shared.geometry.conventions import floor_axes

    assert np.allclose(np.array(floor_axes(np.array([0.0, 0.0, 1.0]))), np.eye(3)[:2])
    for up in (np.array([0.0, 0.0, 1.0]), np.array([0.1, -0.2, 0.97]) / np.linalg.norm([0.1, -0.2, 0.97])):
        e1, e2 = floor_axes(up)
        assert abs(e1 @ up) < 1e-12 and abs(e2 @ up) < 1e-12 and np.allclose(np.cross(e1, e2), up)
