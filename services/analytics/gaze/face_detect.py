"""Is the face seen? A face detector (MediaPipe's short-range BlazeFace, shipped offline with mediapipe 0.10.21) run
on a square window around each fitted person's head. The body keypoint model labels a nose and eyes with full
confidence on a head seen from behind too, so only a look at the face itself tells a head facing the camera from
one facing away (the monocular front/back ambiguity of the fitted head)."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from services.analytics.config import GazeConfig
from services.humans import skeleton
from services.humans.cameras import Camera
from shared.contracts.humans import PersonFit

HEAD = list(skeleton.FACE)
INPUT_PX = 128  # the detector's input side


def head_window(fit: PersonFit, camera: Camera, heads: float, min_head_px: float = 0.0
                ) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) pixels: a square `heads` times the fitted head's width (its widest pair of face joints, at
    its depth: unit-free) around the detected face keypoints, clipped to the image; None when the head is behind
    the camera, narrower than `min_head_px` on screen, or the window is under 8 px."""
    kp = np.asarray(fit.keypoints)[HEAD]
    seen = kp[:, 2] > 0
    face = np.asarray(fit.joints_camera)[HEAD]
    depth = float(face[:, 2].mean())
    if not seen.any() or depth <= 0:
        return None
    width = np.linalg.norm(face[:, None] - face[None], axis=-1).max()
    centre = kp[seen, :2].mean(0)
    head_px = width * camera.K[0, 0] / depth
    if head_px < min_head_px:
        return None
    half = 0.5 * heads * head_px
    x0, y0 = (np.floor(centre - half)).astype(int)
    x1, y1 = (np.ceil(centre + half)).astype(int)
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, camera.width), min(y1, camera.height)
    if x1 - x0 < 8 or y1 - y0 < 8:
        return None
    return int(x0), int(y0), int(x1), int(y1)


class FaceDetector:
    """MediaPipe face detection on head windows; `score` is the best detection's score (0: no face)."""

    def __init__(self) -> None:
        import mediapipe as mp

        self._graph = mp.solutions.face_detection.FaceDetection(model_selection=0, min_detection_confidence=0.1)

    def __enter__(self) -> "FaceDetector":
        return self

    def __exit__(self, *exc: object) -> None:
        self._graph.close()

    def score(self, rgb: np.ndarray, window: tuple[int, int, int, int]) -> float:
        x0, y0, x1, y1 = window
        crop = cv2.resize(np.ascontiguousarray(rgb[y0:y1, x0:x1]), (INPUT_PX, INPUT_PX), interpolation=cv2.INTER_AREA)
        found = self._graph.process(crop).detections
        return max((float(d.score[0]) for d in found), default=0.0) if found else 0.0


def face_scores(detector: FaceDetector, rgb: np.ndarray, fits: Sequence[PersonFit], camera: Camera,
                conf: GazeConfig) -> list[float | None]:
    """Per fit of one frame the face detector's score in its head window (None: no window)."""
    out: list[float | None] = []
    for fit in fits:
        window = head_window(fit, camera, conf.face_window_heads, conf.face_detector_min_head_px)
        out.append(None if window is None else detector.score(rgb, window))
    return out
