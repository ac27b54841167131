"""Is a detected person's face seen? A face detector (MediaPipe's short-range BlazeFace, shipped offline with
mediapipe 0.10.21) run on a square window around each detection's head, in the frame the keypoint pass has already
decoded. The body keypoint model labels a nose and eyes with full confidence on a head seen from behind too, so
only a look at the face itself tells a head facing the camera from one facing away (the monocular front/back
ambiguity of a fitted head: services/analytics/gaze/head_pose.py reads the score).

The window is sized from the 2D keypoints alone (no fit exists yet): the widest pair of the seen face keypoints
(nose, eyes, ears), which is the head's width seen from the front or the back and about two thirds of it in
profile, and never less than `shoulder_heads` of the shoulders' span where that is larger."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Self

import numpy as np
from pydantic import Field

from services.humans import skeleton
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints
from shared.stage_contract import StrictModel

HEAD = list(skeleton.FACE)
SHOULDERS = list(skeleton.joints("left_shoulder", "right_shoulder"))
INPUT_PX = 128  # the detector's input side
Window = tuple[int, int, int, int]  # x0, y0, x1, y1 pixels (x1, y1 exclusive)


class FaceCheckConfig(StrictModel):
    """The face check of the keypoint pass (`humans.keypoints.face`): each detection's `face_score`."""

    enabled: bool = True
    window_heads: float = Field(3.5, gt=1.0)  # the window's side, in head widths
    # A head narrower than this on screen (head_width_px) is not looked at (too few pixels for the detector to find a
    # face: not finding one there says nothing): its face_score is null. 6.5 px of face-keypoint span is the 10 px
    # of fitted head width the analytics-side detector used (the span is 0.64 of it, median over the default demo's
    # fits).
    min_head_px: float = Field(6.5, ge=0.0)
    # The head's width is at least this share of the shoulders' span on screen (a head in profile, whose face
    # keypoints bunch together, with its shoulders seen): a head is about 0.15 m wide, shoulders about 0.4 m.
    shoulder_heads: float = Field(0.35, ge=0.0, le=1.0)
    # Only a face whose box overlaps the head (one head width about the seen face keypoints' mean) is its face.
    face_on_head: bool = True


def head_width_px(person: PersonKeypoints, conf: FaceCheckConfig) -> float | None:
    """The head's width on screen from the seen face keypoints (and shoulders); None when no face keypoint is
    seen."""
    xy, seen = person.xy(), person.conf() > 0
    face = xy[HEAD][seen[HEAD]]
    if not len(face):
        return None
    width = float(np.linalg.norm(face[:, None] - face[None], axis=-1).max())
    if seen[SHOULDERS].all():
        width = max(width, conf.shoulder_heads * float(np.linalg.norm(xy[SHOULDERS[0]] - xy[SHOULDERS[1]])))
    return width


def head_centre(person: PersonKeypoints) -> np.ndarray | None:
    """The mean of the seen face keypoints (pixels), the window's centre before clipping; None: none seen."""
    seen = person.conf()[HEAD] > 0
    return person.xy()[HEAD][seen].mean(0) if seen.any() else None


def head_box(person: PersonKeypoints, conf: FaceCheckConfig) -> Window | None:
    """A square one head width wide about the head's centre (pixels, not clipped); None: no face keypoint seen."""
    width, centre = head_width_px(person, conf), head_centre(person)
    if width is None or centre is None:
        return None
    x0, y0 = np.floor(centre - width / 2).astype(int)
    x1, y1 = np.ceil(centre + width / 2).astype(int)
    return int(x0), int(y0), int(x1), int(y1)


def head_window(person: PersonKeypoints, width: int, height: int, conf: FaceCheckConfig) -> Window | None:
    """A square `conf.window_heads` head widths wide around the seen face keypoints, clipped to the image; None
    when no face keypoint is seen, the head is narrower than `conf.min_head_px` or the window is under 8 px."""
    head_px = head_width_px(person, conf)
    if head_px is None or head_px < conf.min_head_px:
        return None
    centre = head_centre(person)
    half = 0.5 * conf.window_heads * max(head_px, 1.0)
    x0, y0 = np.floor(centre - half).astype(int)
    x1, y1 = np.ceil(centre + half).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, width), min(y1, height)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return int(x0), int(y0), int(x1), int(y1)


class FaceDetector:
    """MediaPipe face detection on head windows; `score` is the best detection's score (0: no face). Close it, or
    use `with`."""

    def __init__(self) -> None:
        import mediapipe as mp

        self._graph = mp.solutions.face_detection.FaceDetection(model_selection=0, min_detection_confidence=0.1)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._graph.close()

    def score(self, rgb: np.ndarray, window: Window, head: Window | None = None) -> float:
        """The best detection's score in `window`; with `head` (a pixel box), only of detections overlapping it."""
        import cv2

        x0, y0, x1, y1 = window
        crop = cv2.resize(np.ascontiguousarray(rgb[y0:y1, x0:x1]), (INPUT_PX, INPUT_PX), interpolation=cv2.INTER_AREA)
        found = self._graph.process(crop).detections or []
        if head is not None:  # in the crop's relative coordinates, as the detections' boxes
            u0, v0 = (head[0] - x0) / (x1 - x0), (head[1] - y0) / (y1 - y0)
            u1, v1 = (head[2] - x0) / (x1 - x0), (head[3] - y0) / (y1 - y0)
            found = [d for d in found if _overlaps(d.location_data.relative_bounding_box, u0, v0, u1, v1)]
        return max((float(d.score[0]) for d in found), default=0.0)


def _overlaps(box, u0: float, v0: float, u1: float, v1: float) -> bool:
    return box.xmin < u1 and u0 < box.xmin + box.width and box.ymin < v1 and v0 < box.ymin + box.height


def face_scores(detector: FaceDetector, rgb: np.ndarray, people: Sequence[PersonKeypoints], conf: FaceCheckConfig
                ) -> list[float | None]:
    """Per detection of one frame the face detector's score in its head window (None: no window). With
    `conf.face_on_head`, a face counts only where its box overlaps the head (`head_box`): the window, 3.5 heads wide,
    also holds a neighbour's face in a two-shot, and a head turned away beside a face must not take its score."""
    h, w = rgb.shape[:2]
    windows = [head_window(p, w, h, conf) for p in people]
    return [None if win is None else round(detector.score(rgb, win, head_box(p, conf) if conf.face_on_head else None), 4)
            for p, win in zip(people, windows)]


def with_face_scores(frame: KeypointFrame, scores: Sequence[float | None]) -> KeypointFrame:
    """The frame's detections with their `face_score` set."""
    people = [p.model_copy(update={"face_score": s}) for p, s in zip(frame.people, scores, strict=True)]
    return frame.model_copy(update={"people": people})


class FaceCheck:
    """The keypoint pass's face check, frame by frame: `check(rgb, frame)` sets each detection's face_score. The
    detector is built on first use, and one failing on a frame is tried again on a fresh instance; failing twice
    leaves that frame's scores None (a warning), not the stage failed. `seconds`: the time spent in it."""

    def __init__(self, conf: FaceCheckConfig, warn: Callable[[str], None]) -> None:
        from services.persons.recovery import FreshOnFailure

        self.conf, self.seconds = conf, 0.0
        self._warn = warn
        self._detector: FreshOnFailure[FaceDetector] = FreshOnFailure(FaceDetector)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._detector.close()

    def check(self, rgb: np.ndarray, frame: KeypointFrame) -> KeypointFrame:
        from services.persons.recovery import ModelFailure

        if not self.conf.enabled or not frame.people:
            return frame
        t0 = time.perf_counter()
        try:
            scores = self._detector.call(lambda d: face_scores(d, rgb, frame.people, self.conf),
                                         on_retry=lambda why: self._warn(
                                             f"frame {frame.image}: the face detector failed ({why}); retried"))
        except ModelFailure as exc:
            self._warn(f"frame {frame.image}: the face detector failed twice ({exc}): no face scores there")
            return frame
        finally:
            self.seconds += time.perf_counter() - t0
        return with_face_scores(frame, scores)
