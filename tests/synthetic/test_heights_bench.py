"""bench/sitcom/heights.py: the mixed detections (detected pixels at the visible joints, true pixels at the detected
ones) and the pair's joint errors in the truth world."""

from types import SimpleNamespace

import numpy as np

from bench.sitcom.heights import joint_errors, mixed_keypoints
from services.humans import skeleton
from shared.contracts.boxes import Box
from shared.contracts.keypoints import PersonKeypoints
from shared.geometry.similarity import Similarity

N = skeleton.NUM_JOINTS


def _detection(xy: np.ndarray, conf: np.ndarray) -> PersonKeypoints:
    return PersonKeypoints(joints=xy.tolist(), confidence=conf.tolist(), box=Box(x0=0, y0=0, x1=100, y1=200), score=1.0)


def test_detected_visible_drops_the_hidden_joints_and_true_detected_keeps_the_detectors_joints():
    rng = np.random.default_rng(0)
    true_px, det_px = rng.uniform(0, 100, (N, 2)), rng.uniform(0, 100, (N, 2))
    conf = np.linspace(0.0, 1.0, N)  # joint 0 not detected
    visible = np.arange(N) % 2 == 0
    det, person = _detection(det_px, conf), SimpleNamespace(joints_px=true_px.tolist(), joint_visible=visible.tolist())

    seen = mixed_keypoints(det, person, "detected_visible")
    assert np.allclose(seen.conf(), np.where(visible, conf, 0.0))
    assert np.allclose(seen.xy(), det_px)

    moved = mixed_keypoints(det, person, "true_detected")
    assert np.allclose(moved.conf(), conf)
    assert np.allclose(moved.xy()[1:], true_px[1:]) and np.allclose(moved.xy()[0], 0.0)


def test_joint_errors_map_a_fit_in_the_scaled_sfm_cameras_into_the_truth_world():
    rng = np.random.default_rng(1)
    truth = rng.normal(size=(2, N, 3))
    sim = Similarity(scale=2.0, rotation=np.eye(3), translation=np.array([1.0, 0.0, 0.0]))
    per_unit = 0.5  # the fit's metric world is the SfM world x 0.5; the truth is the SfM world x 2 (+ a shift)
    metric = (truth - sim.translation) / sim.scale * per_unit
    metric[1, 3] += [0.0, 0.0, 0.25 * per_unit / sim.scale]  # 25 cm off in the truth world
    pair = SimpleNamespace(joints_a=metric[0], joints_b=metric[1])
    people = tuple(SimpleNamespace(joints_world=t.tolist()) for t in truth)
    err = joint_errors(pair, people, (sim, per_unit))
    expected = np.zeros((2, N))
    expected[1, 3] = 0.25
    assert np.allclose(err, expected)
    assert np.allclose(joint_errors(SimpleNamespace(joints_a=truth[0], joints_b=truth[1]), people, None), 0.0)
