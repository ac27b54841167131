"""BlazePose on real person crops (pose2sim_lab video frame), boxes from the OpenPose detections."""

from __future__ import annotations

import numpy as np
import pytest

from tests.humans.humans_synth import POSE2SIM_TRIAL
from services.humans import skeleton
from services.humans.keypoints.io import parse_openpose
from shared.errors import InputError


def _first_frame_and_openpose():
    """The first frame of pose2sim's cam01 (RGB) and its tallest OpenPose detection; skips without the data."""
    pytest.importorskip("mediapipe")
    import cv2

    video = POSE2SIM_TRIAL / "videos" / "cam01.mp4"
    detections = POSE2SIM_TRIAL / "pose" / "cam01_json" / "cam01.0000.json"
    if not video.is_file() or not detections.is_file():
        pytest.skip(f"pose2sim_lab data absent ({video})")
    ok, bgr = cv2.VideoCapture(str(video)).read()
    assert ok
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), max(parse_openpose(detections).people, key=lambda p: p.box.height)


def _agrees_with_openpose(person, openpose) -> None:
    both = (person.conf() > 0.5) & (openpose.conf() > 0.3)
    assert both.sum() >= 10
    err = np.linalg.norm(person.xy()[both] - openpose.xy()[both], axis=-1)
    # Two detectors on the same body agree to a small fraction of its ~900 px height.
    assert np.median(err) < 0.05 * openpose.box.height


def test_blazepose_on_pose2sim_frame():
    rgb, openpose = _first_frame_and_openpose()
    from services.humans.keypoints.mediapipe import BlazePoseEstimator

    with BlazePoseEstimator() as est:
        frame = est.estimate(rgb, [openpose.box, (0, 0, 3, 3)])
        with pytest.raises(InputError):
            est.estimate(rgb[..., 0], [openpose.box])
    assert len(frame.people) == 1 and frame.skipped[0].index == 1
    person = frame.people[0]
    assert person.source == "blazepose33"
    assert person.confidence[skeleton.JOINT_INDEX["left_small_toe"]] == 0.0
    _agrees_with_openpose(person, openpose)


def test_the_landmark_model_alone_finds_the_body_of_a_box_and_no_one_in_grey():
    """MediaPipe's landmark subgraph without its person detector (LandmarkModelGraph), on the person's box of a
    real frame: the same body as the OpenPose detection; on a grey square, its presence flag says no one."""
    rgb, openpose = _first_frame_and_openpose()
    from services.humans.keypoints.config import MediapipeConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator, LandmarkModelGraph

    with LandmarkModelGraph() as alone:
        assert alone.process(np.full((256, 256, 3), 127, np.uint8)).pose_landmarks is None
    # The estimator's crop step answered by the landmark model alone: the box's square crop, no person detector.
    with BlazePoseEstimator(MediapipeConfig(crop_margins=(0.15,)), graph=LandmarkModelGraph()) as est:
        person = est.estimate_person(rgb, openpose.box, [])
    assert getattr(person, "source", None) == "blazepose33", person
    _agrees_with_openpose(person, openpose)
