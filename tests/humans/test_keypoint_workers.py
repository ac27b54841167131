"""The humans stage's keypoint step on several frames at once (`KeypointsConfig.workers`): the same keypoints, warnings
and errors as one frame at a time, frames whose left/right check depends on the frames before them included, and a
cancellation that stops the work. Model-free (a fake detector seeing what each frame's pixels say), then the real
models on pose2sim frames where BlazePose swaps left and right (skipped where the data set is absent)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.humans import inputs, skeleton
from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.io import make_person
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame
from shared.contracts.keypoints import KeypointFrame
from shared.errors import Cancelled, InputError
from shared.stage_context import SilentContext
from shared.store.local import LocalStore
from tests.humans.fake_pose import BLAZEPOSE, landmarks, standing

MIRROR = {name: name.replace("left", "@").replace("right", "left").replace("@", "right") for name in BLAZEPOSE}


def _store(tmp_path: Path, shots: list[int], size: tuple[int, int] = (32, 24)) -> tuple[LocalStore, list[CameraFrame]]:
    """Frames whose first pixel holds their number, `shots[s]` frames in shot s."""
    store, frames, k = LocalStore(tmp_path / "store"), [], 0
    for s, count in enumerate(shots):
        for _ in range(count):
            name = f"images/f{k:03d}.png"
            store.put_bytes(keys.FRAMES_PREFIX + name,
                            cv2.imencode(".png", np.full((size[1], size[0], 3), k, np.uint8))[1].tobytes())
            frames.append(CameraFrame(image_name=name, width=size[0], height=size[1], shot=f"s{s}"))
            k += 1
    return store, frames


class SeenDetector:
    """One person walking right, whose left/right labels BlazePose swaps on every fourth frame (the whole body: the
    left/right check swaps them back against the frame before); some frames take longer than others."""

    calls: list[int] = []

    def __init__(self, conf: KeypointsConfig, timing) -> None:
        self.conf, self.timing = conf, timing

    def detect_alone(self, rgb: np.ndarray, name: str) -> tuple[KeypointFrame, list]:
        k = int(rgb[0, 0, 0])
        self.calls.append(k)
        time.sleep(0.002 * (k * 7 % 3))  # later frames may finish first
        points = standing(60 + 3 * k, 20, 200)
        if k % 4 == 2:
            points = {MIRROR[n]: p for n, p in points.items()}
        xy, vis = landmarks(points, 0.9)
        person = make_person(xy, vis, skeleton.FROM_BLAZEPOSE33, source="blazepose33", image=name, index=0,
                             config=self.conf.parse)
        return KeypointFrame(image=name, people=[person]), []  # no box yielded nobody: no track gaps

    def close(self) -> None:
        pass


def _keypoints(store, frames, workers: int, ctx=None) -> dict:
    conf = KeypointsConfig(workers=workers, face={"enabled": False})
    found, timings = inputs.episode_keypoints(conf, None, store, frames, None, ctx or SilentContext())
    assert timings["keypoint_workers"] == min(workers, len(frames))
    return {name: f.model_dump() for name, f in found.items()}


def test_frames_detected_at_once_give_the_keypoints_of_one_frame_at_a_time(tmp_path, monkeypatch):
    monkeypatch.setattr(inputs, "KeypointDetector", SeenDetector)
    store, frames = _store(tmp_path, [7, 5])
    progress = SilentContext()
    one = _keypoints(store, frames, 1, progress)
    assert list(one) == [f.image_name for f in frames]
    for workers in (2, 3, 8):
        ctx = SilentContext()
        assert _keypoints(store, frames, workers, ctx) == one
        assert ctx.events == progress.events  # a progress report per frame, in frame order
    assert [m for _, m in progress.events[:len(frames)]] == [f"keypoints of {f.image_name}" for f in frames]
    # the swapped frames came out as the person walks: left/right checked against the frame before, in order
    for k in (2, 6, 10):
        person = KeypointFrame.model_validate(one[frames[k].image_name]).people[0]
        left, right = skeleton.joints("left_shoulder", "right_shoulder")
        assert person.xy()[left, 0] > person.xy()[right, 0], k
    first = KeypointFrame.model_validate(one[frames[7].image_name]).people[0]  # frame 7 opens shot s1: not compared
    assert first.xy()[left, 0] > first.xy()[right, 0]


class DetectedContext(SilentContext):
    """Records, with each progress report, the frames the detector has been given so far."""

    def __init__(self) -> None:
        super().__init__()
        self.given: list[set[int]] = []

    def progress(self, fraction: float, message: str) -> None:
        super().progress(fraction, message)
        self.given.append(set(SeenDetector.calls))


def test_a_frames_progress_is_told_once_it_is_detected_not_when_it_is_handed_to_a_worker(tmp_path, monkeypatch):
    monkeypatch.setattr(inputs, "KeypointDetector", SeenDetector)
    monkeypatch.setattr(SeenDetector, "calls", [])
    store, frames = _store(tmp_path, [9])
    ctx = DetectedContext()
    _keypoints(store, frames, 3, ctx)
    told = [(m, given) for (_, m), given in zip(ctx.events, ctx.given) if m.startswith("keypoints of")]
    assert [m for m, _ in told] == [f"keypoints of {f.image_name}" for f in frames]
    for k, (_, given) in enumerate(told):
        assert k in given, f"frame {k} reported before its detection began"


def test_a_frame_failing_in_a_worker_gives_the_warnings_and_errors_of_one_frame_at_a_time(tmp_path, monkeypatch):
    from tests.persons.test_model_recovery import FlakyModel

    store, frames = _store(tmp_path, [6])
    warned = {}
    for workers in (1, 3):
        bad = {2: 1, 4: 2}  # frame 2 fails once (retried), frame 4 twice (no people there)

        class Flaky(SeenDetector):
            def detect_alone(self, rgb, name):
                FlakyModel(bad).mask(rgb)
                return super().detect_alone(rgb, name)

        monkeypatch.setattr(inputs, "KeypointDetector", Flaky)
        ctx = SilentContext()
        found = _keypoints(store, frames, workers, ctx)
        assert [len(f["people"]) for f in found.values()] == [1, 1, 1, 1, 0, 1]
        warned[workers] = ctx.warnings
    assert warned[3] == warned[1]
    assert "f002.png: the keypoint model failed (RuntimeError: failed to reshape runtime); retried" in warned[1][0]
    assert "f004.png: the keypoint model failed twice" in warned[1][-1] and "no people there" in warned[1][-1]

    class Refused(SeenDetector):
        def detect_alone(self, rgb, name):
            if int(rgb[0, 0, 0]) == 3:
                raise InputError(f"frame {name}: expected an HxWx3 uint8 RGB image")
            return super().detect_alone(rgb, name)

    monkeypatch.setattr(inputs, "KeypointDetector", Refused)
    errors = {}
    for workers in (1, 3):
        with pytest.raises(InputError) as err:
            _keypoints(store, frames, workers)
        errors[workers] = err.value.message
    assert errors[3] == errors[1] == "frame images/f003.png: expected an HxWx3 uint8 RGB image"


def test_a_cancelled_job_stops_the_keypoint_workers(tmp_path, monkeypatch):
    class Cancelling(SilentContext):
        def cancelled(self) -> bool:
            return len(self.events) > 3

    monkeypatch.setattr(inputs, "KeypointDetector", SeenDetector)
    store, frames = _store(tmp_path, [40])
    SeenDetector.calls = []
    before = threading.active_count()
    with pytest.raises(Cancelled):
        _keypoints(store, frames, 2, Cancelling())
    assert len(SeenDetector.calls) <= 8  # at most a few frames ahead of the cancellation
    assert threading.active_count() == before  # the worker threads ended


POSE2SIM_CAM02 = [35, 40, 45, 50, 55, 60, 65]  # BlazePose labels the left side as right on some of these


def test_the_real_models_give_the_same_keypoints_on_two_workers(tmp_path):
    pytest.importorskip("mediapipe")
    from tests.humans.test_front_end import _video_frames

    shown = _video_frames(2, POSE2SIM_CAM02)
    store = LocalStore(tmp_path / "store")
    frames = []
    for f, rgb in shown.items():
        name = f"images/cam02_{f:04d}.png"
        store.put_bytes(keys.FRAMES_PREFIX + name, cv2.imencode(".png", rgb[..., ::-1])[1].tobytes())
        frames.append(CameraFrame(image_name=name, width=rgb.shape[1], height=rgb.shape[0], shot="s0"))
    runs = {}
    for workers in (1, 2):
        conf = KeypointsConfig.model_validate({"detector": {"num_threads": 1}, "workers": workers})
        found, _ = inputs.episode_keypoints(conf, None, store, frames, None, SilentContext())
        runs[workers] = {name: f.model_dump() for name, f in found.items()}
    assert sum(len(f["people"]) for f in runs[1].values()) >= len(frames) // 2
    assert runs[2] == runs[1]


def test_the_worker_count_is_refused_outside_its_range():
    from pydantic import ValidationError

    assert KeypointsConfig().workers is None  # the cores this process may use
    for bad in (0, 17):
        with pytest.raises(ValidationError):
            KeypointsConfig(workers=bad)
