"""The keypoint pass's face check (services/persons/face.py): each detection's face_score, on a real face (the
astronaut portrait scikit-image ships), on a frame without one, on heads too small to look at, and through the
humans stage's keypoint pass, detected or precomputed."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.humans import skeleton
from services.persons.face import (
    FaceCheck,
    FaceCheckConfig,
    FaceDetector,
    face_scores,
    head_window,
)
from shared.contracts.boxes import Box
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints
from shared.stage_context import SilentContext

NOSE, LEFT_EYE, RIGHT_EYE, LEFT_EAR, RIGHT_EAR = skeleton.joints("nose", "left_eye", "right_eye", "left_ear",
                                                                  "right_ear")
LEFT_SHOULDER, RIGHT_SHOULDER = skeleton.joints("left_shoulder", "right_shoulder")


def person(face: dict[int, tuple[float, float]], shoulders: tuple[tuple[float, float], ...] = ()) -> PersonKeypoints:
    """A detection with these face joints (and shoulders) seen, the rest not."""
    xy, conf = np.zeros((skeleton.NUM_JOINTS, 2)), np.zeros(skeleton.NUM_JOINTS)
    for j, p in {**face, **dict(zip((LEFT_SHOULDER, RIGHT_SHOULDER), shoulders))}.items():
        xy[j], conf[j] = p, 1.0
    seen = xy[conf > 0]
    return PersonKeypoints(joints=xy.tolist(), confidence=conf.tolist(), box=Box.bounding(seen).grown(0.5),
                           score=1.0, source="test")


def frontal(cx: float, cy: float, ear_span: float) -> dict[int, tuple[float, float]]:
    s = ear_span / 2
    return {NOSE: (cx, cy + 0.3 * s), LEFT_EYE: (cx + 0.4 * s, cy), RIGHT_EYE: (cx - 0.4 * s, cy),
            LEFT_EAR: (cx + s, cy + 0.1 * s), RIGHT_EAR: (cx - s, cy + 0.1 * s)}


# the astronaut's face in skimage.data.astronaut() (512 x 512): eyes at y ~ 105, ears ~ 130 px apart
ASTRONAUT_FACE = frontal(212.0, 105.0, 80.0)


@pytest.fixture(scope="module")
def astronaut() -> np.ndarray:
    from skimage import data

    return np.ascontiguousarray(data.astronaut())


@pytest.fixture(scope="module")
def detector():
    with FaceDetector() as d:
        yield d


def test_the_window_is_sized_from_the_face_and_the_shoulders():
    conf = FaceCheckConfig()
    x0, y0, x1, y1 = head_window(person(frontal(100.0, 80.0, 20.0)), 640, 360, conf)
    assert x1 - x0 == pytest.approx(conf.window_heads * 20.0, abs=2) and y1 - y0 == pytest.approx(70, abs=2)
    # in profile the face joints bunch together: the shoulders' span keeps the window a head's size
    profile = {NOSE: (100.0, 80.0), LEFT_EYE: (97.0, 78.0), RIGHT_EYE: (96.0, 78.0), LEFT_EAR: (90.0, 80.0)}
    assert head_window(person(profile), 640, 360, conf)[2] - head_window(person(profile), 640, 360, conf)[0] == \
        pytest.approx(conf.window_heads * 10.0, abs=2)
    x0, _, x1, _ = head_window(person(profile, ((70.0, 120.0), (130.0, 120.0))), 640, 360, conf)
    assert x1 - x0 == pytest.approx(conf.window_heads * conf.shoulder_heads * 60.0, abs=2)
    # too small to look at, or no face joint seen: no window (no "no face found" that would turn the head away)
    assert head_window(person(frontal(100.0, 80.0, 0.9 * conf.min_head_px)), 640, 360, conf) is None
    assert head_window(person(frontal(100.0, 80.0, 1.1 * conf.min_head_px)), 640, 360, conf) is not None
    assert head_window(person({}, ((92.0, 120.0), (112.0, 120.0))), 640, 360, conf) is None


def test_a_face_is_found_on_a_face_and_not_on_a_wall(detector, astronaut):
    conf = FaceCheckConfig()
    grey = np.full_like(astronaut, 127)
    (on_face,) = face_scores(detector, astronaut, [person(ASTRONAUT_FACE)], conf)
    (on_wall,) = face_scores(detector, grey, [person(ASTRONAUT_FACE)], conf)
    (elsewhere,) = face_scores(detector, astronaut, [person(frontal(420.0, 420.0, 80.0))], conf)  # the suit
    assert on_face > 0.9 and on_wall < 0.1 and elsewhere < 0.5


def test_a_face_beside_the_head_in_its_window_is_not_its_face(detector, astronaut):
    # a head 120 px right of the astronaut's face: its 3.5-head window holds her face, the head itself does not
    beside = person(frontal(332.0, 105.0, 80.0))
    (anywhere,) = face_scores(detector, astronaut, [beside], FaceCheckConfig(face_on_head=False))
    (on_head,) = face_scores(detector, astronaut, [beside], FaceCheckConfig())
    (own,) = face_scores(detector, astronaut, [person(ASTRONAUT_FACE)], FaceCheckConfig())
    assert anywhere > 0.5 and on_head == 0.0 and own > 0.9


def _store_with(tmp_path: Path, frames: dict[str, np.ndarray]):
    from shared.contracts import artifacts as keys
    from shared.contracts.cameras import CameraFrame
    from shared.store.local import LocalStore

    store = LocalStore(tmp_path / "store")
    cams = []
    for name, rgb in frames.items():
        store.put_bytes(keys.FRAMES_PREFIX + name, cv2.imencode(".png", rgb[..., ::-1])[1].tobytes())
        cams.append(CameraFrame(image_name=name, width=rgb.shape[1], height=rgb.shape[0], shot="s0"))
    return store, cams


def test_the_detect_pass_scores_each_detection_on_the_frame_it_decoded(tmp_path, monkeypatch, astronaut):
    from services.humans import inputs
    from services.humans.keypoints.config import KeypointsConfig

    store, cams = _store_with(tmp_path, {"face.png": astronaut, "grey.png": np.full_like(astronaut, 127)})

    class Detector:  # the person boxes and BlazePose: a face-sized detection and a tiny one on every frame
        def __init__(self, conf, timing) -> None:
            pass

        def new_sequence(self) -> None:
            pass

        def detect_alone(self, rgb: np.ndarray, image_name: str) -> tuple[KeypointFrame, list]:
            people = [person(ASTRONAUT_FACE), person(frontal(400, 400, 4))]
            return KeypointFrame(image=image_name, people=people), []  # no box yielded nobody: no track gaps

        def close(self) -> None:
            pass

    monkeypatch.setattr(inputs, "KeypointDetector", Detector)
    found, timings = inputs.episode_keypoints(KeypointsConfig(), None, store, cams, None, SilentContext())
    (face, tiny), (grey, tiny_grey) = found["face.png"].people, found["grey.png"].people
    assert face.face_score > 0.9 and grey.face_score < 0.1 and tiny.face_score is None is tiny_grey.face_score
    assert timings["face_check_s"] > 0
    off, _ = inputs.episode_keypoints(KeypointsConfig(face={"enabled": False}), None, store, cams, None,
                                      SilentContext())
    assert all(p.face_score is None for f in off.values() for p in f.people)


def test_precomputed_keypoints_are_scored_on_the_stored_frames(tmp_path, astronaut):
    from services.humans import inputs
    from services.humans.keypoints.config import KeypointsConfig

    store, cams = _store_with(tmp_path, {"face.png": astronaut})
    from shared.contracts.cameras import CameraFrame

    cams.append(CameraFrame(image_name="gone.png", width=512, height=512, shot="s0"))  # not in the store
    episode = tmp_path / "episode"
    (episode / "openpose").mkdir(parents=True)
    p = person(ASTRONAUT_FACE, ((150.0, 220.0), (280.0, 220.0)))
    xy, c = skeleton.to_body25(p.xy(), p.conf())
    body25 = {"people": [{"pose_keypoints_2d": np.c_[xy, c].reshape(-1).tolist()}]}
    for name in ("face", "gone"):
        (episode / "openpose" / f"{name}_keypoints.json").write_text(json.dumps(body25))
    ctx = SilentContext()
    found, timings = inputs.episode_keypoints(KeypointsConfig(source="openpose"), episode, store, cams, None, ctx)
    assert found["face.png"].people[0].face_score > 0.9 and found["gone.png"].people[0].face_score is None
    assert any("not in the store" in w and "no face scores" in w for w in ctx.warnings) and "face_check_s" in timings


def test_a_failing_face_detector_leaves_the_frame_unscored_not_the_stage_failed(astronaut, monkeypatch):
    from services.persons import face

    class Broken:
        def score(self, rgb, window):
            raise RuntimeError("XNNPack delegate failed")

        def close(self) -> None:
            pass

    monkeypatch.setattr(face, "FaceDetector", Broken)
    ctx = SilentContext()
    with FaceCheck(FaceCheckConfig(), ctx.warn) as check:
        frame = check.check(astronaut, KeypointFrame(image="a.png", people=[person(ASTRONAUT_FACE)]))
    assert frame.people[0].face_score is None
    assert any("retried" in w for w in ctx.warnings) and any("failed twice" in w for w in ctx.warnings)
