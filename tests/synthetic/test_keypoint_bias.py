"""bench/sitcom/keypoint_bias.py: detected-minus-true 2D offsets read in the person's torso frame."""

import numpy as np

from bench.sitcom.keypoint_bias import torso_offsets
from services.humans import skeleton


def _person(angle: float) -> np.ndarray:
    """23 joints [px], a 100 px torso leaning by `angle` from image up, the hips at (300, 400)."""
    up = np.array([np.sin(angle), -np.cos(angle)])
    xy = np.tile([300.0, 400.0], (skeleton.NUM_JOINTS, 1))
    xy[list(skeleton.SHOULDERS)] += 100.0 * up
    return xy


def test_hips_drawn_towards_the_shoulders_read_as_a_positive_along_offset_at_any_lean():
    for angle in (0.0, 0.7):
        true = _person(angle)
        up = (true[skeleton.SHOULDERS[0]] - true[skeleton.HIPS[0]]) / 100.0
        detected = true.copy()
        detected[list(skeleton.HIPS)] += 10.0 * up  # 0.1 torso towards the shoulders
        detected[skeleton.JOINT_INDEX["nose"]] += 20.0 * np.array([-up[1], up[0]])  # 0.2 torso across
        off = torso_offsets(detected, true)
        assert off is not None
        assert np.allclose(off[list(skeleton.HIPS)], [[0.1, 0.0], [0.1, 0.0]])
        assert np.allclose(off[skeleton.JOINT_INDEX["nose"]], [0.0, 0.2])
        assert np.allclose(np.delete(off, list(skeleton.HIPS) + [skeleton.JOINT_INDEX["nose"]], 0), 0.0)


def test_a_person_without_a_torso_in_the_image_is_left_out():
    true = np.tile([300.0, 400.0], (skeleton.NUM_JOINTS, 1))
    assert torso_offsets(true.copy(), true) is None
