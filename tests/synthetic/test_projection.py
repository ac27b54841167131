"""The one world-to-pixel projection (shared/geometry/conventions.project) and the fitted-skeleton drawing of
the episode pictures, which must leave out joints behind the camera."""

from __future__ import annotations

import numpy as np

from evaluation.episode.pictures import draw_fit
from services.humans import skeleton
from shared.geometry.conventions import look_at, project

K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]])
# At (0, 0, 1) looking along world +y, z up: world x is the image's right, world -z its down.
C2W = look_at(np.array([0.0, 0.0, 1.0]), np.array([0.0, 5.0, 1.0]))


def test_project_gives_pixels_and_depth():
    uv, z = project(K, C2W, np.array([[0.5, 2.0, 1.2], [0.0, 4.0, 1.0], [0.0, -1.0, 1.0]]))
    # camera coordinates (0.5, -0.2, 2) and (0, 0, 4): u = f x / z + cx, v = f y / z + cy
    assert np.allclose(uv[:2], [[65.0, 20.0], [40.0, 30.0]]) and np.allclose(z, [2.0, 4.0, -1.0])


def test_a_joint_behind_the_camera_is_not_drawn():
    rng = np.random.default_rng(0)
    joints = np.column_stack([rng.uniform(-0.3, 0.3, skeleton.NUM_JOINTS), np.full(skeleton.NUM_JOINTS, 3.0),
                              rng.uniform(0.3, 1.7, skeleton.NUM_JOINTS)])
    wrist = skeleton.JOINT_INDEX["left_wrist"]
    joints[wrist] = (0.4, -1.0, 0.7)  # behind the camera (where dividing by a clamped depth put it at pixel 0, 0)
    img = np.zeros((60, 80, 3), np.uint8)
    draw_fit(img, joints, K, C2W, (255, 255, 255), thickness=1)
    front = np.delete(np.arange(skeleton.NUM_JOINTS), wrist)
    uv, _ = project(K, C2W, joints[front])
    ys, xs = np.nonzero(img.any(-1))
    assert len(xs) > 0  # the other bones are drawn
    # Every drawn pixel lies on a bone between joints in front: inside their projections' box.
    assert xs.min() >= uv[:, 0].min() - 2 and xs.max() <= uv[:, 0].max() + 2
    assert ys.min() >= uv[:, 1].min() - 2 and ys.max() <= uv[:, 1].max() + 2
