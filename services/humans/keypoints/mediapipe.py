"""2D keypoints with MediaPipe BlazePose, one person crop at a time, mapped to the 23-joint skeleton.

BlazePose is single-person, so people are found first (any detector: pass its boxes) and each box,
grown by a margin and squared, is run through `mp.solutions.pose` (model_complexity=1,
static_image_mode=True: the variant whose model ships in the mediapipe 0.10.21 wheel, offline).
Landmark visibility becomes the joint confidence; BlazePose has no small toe (confidence 0) and its
foot_index stands for the big toe.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from services.humans import skeleton
from services.humans.keypoints.config import MediapipeConfig
from shared.contracts.boxes import Box
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints, SkippedDetection
from services.humans.keypoints.io import make_person
from shared.errors import InputError, StageNotAvailable


class BlazePoseEstimator:
    """Owns one `mp.solutions.pose.Pose` graph; use as a context manager or call `close()`."""

    def __init__(self, config: MediapipeConfig | None = None) -> None:
        self.config = config or MediapipeConfig()
        try:
            from mediapipe.python.solutions import pose as mp_pose
        except ImportError as exc:  # pragma: no cover - dependency is declared
            raise StageNotAvailable("mediapipe 0.10.21 is needed for BlazePose keypoints") from exc
        self._pose = mp_pose.Pose(
            static_image_mode=True,
            model_complexity=1,
            enable_segmentation=False,
            min_detection_confidence=self.config.min_detection_confidence,
        )

    def __enter__(self) -> "BlazePoseEstimator":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._pose is not None:
            self._pose.close()
            self._pose = None

    def estimate(self, image_rgb: np.ndarray, boxes: Sequence[Any], image: str = "") -> KeypointFrame:
        """Keypoints for each box of an RGB uint8 image [H,W,3]. Boxes are `Box`, objects with
        x0/y0/x1/y1 (e.g. services.persons' PersonBox) or (x0, y0, x1, y1) tuples."""
        if image_rgb is None or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise InputError(f"expected an RGB image [H,W,3], got shape {getattr(image_rgb, 'shape', None)}")
        if self._pose is None:
            raise RuntimeError("BlazePoseEstimator is closed")
        img = np.ascontiguousarray(image_rgb, dtype=np.uint8)
        h, w = img.shape[:2]
        frame = KeypointFrame(image=image)
        for index, raw in enumerate(boxes):
            box = Box.of(raw)
            crop = self._crop_window(box, w, h)
            if crop is None:
                frame.skipped.append(SkippedDetection(image=image, index=index, reason="box too small or outside the image"))
                continue
            x0, y0, x1, y1 = crop
            result = self._pose.process(img[y0:y1, x0:x1])
            if result.pose_landmarks is None:
                frame.skipped.append(SkippedDetection(image=image, index=index, reason="BlazePose found no person in the box"))
                continue
            lm = result.pose_landmarks.landmark
            xy = np.array([[p.x * (x1 - x0) + x0, p.y * (y1 - y0) + y0] for p in lm])
            vis = np.array([p.visibility for p in lm])
            # Landmarks BlazePose extrapolates outside the crop are guesses: drop them.
            inside = (xy[:, 0] >= x0) & (xy[:, 0] < x1) & (xy[:, 1] >= y0) & (xy[:, 1] < y1)
            item = make_person(
                xy, np.where(inside, vis, 0.0), skeleton.FROM_BLAZEPOSE33, source="blazepose33", image=image,
                index=index, config=self.config.parse, box=box,
            )
            (frame.people if isinstance(item, PersonKeypoints) else frame.skipped).append(item)
        return frame

    def _crop_window(self, box: Box, w: int, h: int) -> tuple[int, int, int, int] | None:
        side = max(box.width, box.height) * (1 + 2 * self.config.crop_margin)
        if side < self.config.min_box_side_px:
            return None
        cx, cy = 0.5 * (box.x0 + box.x1), 0.5 * (box.y0 + box.y1)
        x0, y0 = int(max(0, np.floor(cx - side / 2))), int(max(0, np.floor(cy - side / 2)))
        x1, y1 = int(min(w, np.ceil(cx + side / 2))), int(min(h, np.ceil(cy + side / 2)))
        if x1 - x0 < self.config.min_box_side_px or y1 - y0 < self.config.min_box_side_px:
            return None
        return x0, y0, x1, y1
