"""2D keypoints with MediaPipe BlazePose, one person crop at a time, mapped to the 23-joint skeleton.

BlazePose is single-person, so people are found first (any detector: pass its boxes) and each box,
grown by a margin and squared, with the other boxes masked out (crops.py), is run through `mp.solutions.pose` (model_complexity=1,
static_image_mode=True: the variant whose model ships in the mediapipe 0.10.21 wheel, offline).
Landmark visibility becomes the joint confidence; BlazePose has no small toe (confidence 0) and its
foot_index stands for the big toe.
"""

from __future__ import annotations

from typing import Any, Protocol, Sequence

import numpy as np

from services.humans import skeleton
from services.humans.keypoints.config import MediapipeConfig
from shared.contracts.boxes import Box
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints, SkippedDetection
from services.humans.keypoints.crops import Window, masked_crop, ownership_problem, square_window
from services.humans.keypoints.io import make_person
from shared.errors import InputError, StageNotAvailable


class PoseGraph(Protocol):
    """What is used of `mp.solutions.pose.Pose`: `process(rgb)` gives an object whose `pose_landmarks` is None
    or has 33 `landmark`s with x, y (fractions of the image) and visibility."""

    def process(self, image: np.ndarray) -> Any: ...

    def close(self) -> None: ...


class BlazePoseEstimator:
    """Owns one `mp.solutions.pose.Pose` graph (or the `graph` given); use as a context manager or call `close()`."""

    def __init__(self, config: MediapipeConfig | None = None, graph: PoseGraph | None = None) -> None:
        self.config = config or MediapipeConfig()
        if graph is not None:
            self._pose: PoseGraph | None = graph
            return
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

    def estimate(self, image_rgb: np.ndarray, boxes: Sequence[Any], image: str = "",
                 others: Sequence[Any] = ()) -> KeypointFrame:
        """Keypoints for each box of an RGB uint8 image [H,W,3]. Boxes are `Box`, objects with
        x0/y0/x1/y1 (e.g. services.persons' PersonBox) or (x0, y0, x1, y1) tuples. Each box's crop has
        the other boxes (and `others`: people found but not asked for) masked out (see crops.py)."""
        if image_rgb is None or image_rgb.ndim != 3 or image_rgb.shape[2] != 3:
            raise InputError(f"expected an RGB image [H,W,3], got shape {getattr(image_rgb, 'shape', None)}")
        if self._pose is None:
            raise RuntimeError("BlazePoseEstimator is closed")
        img = np.ascontiguousarray(image_rgb, dtype=np.uint8)
        wanted = [Box.of(b) for b in boxes]
        extra = [Box.of(b) for b in others]
        frame = KeypointFrame(image=image)
        for index, box in enumerate(wanted):
            rest = (wanted[:index] + wanted[index + 1:] + extra) if self.config.mask_others else []
            item = self.estimate_person(img, box, rest, image=image, index=index)
            (frame.people if isinstance(item, PersonKeypoints) else frame.skipped).append(item)
        return frame

    def estimate_person(self, img: np.ndarray, box: Box, others: Sequence[Box], image: str = "", index: int = 0
                        ) -> PersonKeypoints | SkippedDetection:
        """The box's own person: each crop margin in turn (others masked), re-grown to the landmarks'
        extent when they spill out of the crop, until the keypoints pass the ownership check."""
        h, w = img.shape[:2]
        reason = "box too small or outside the image"
        for margin in self.config.crop_margins:
            window = square_window(box, margin, w, h, self.config.min_box_side_px)
            if window is None:
                continue
            found = self._run(img, window, box, others)
            if found is None:
                reason = "BlazePose found no person in the box"
                continue
            xy, vis, outside = found
            region, person_box = box.grown(self.config.own_box_margin), box
            if outside > self.config.regrow_outside_share:
                # The box holds part of a body (legs only, cut at the knees): crop the body BlazePose sees,
                # from its confident landmarks only (low-visibility ones are guesses, often on a neighbour).
                sure = xy[vis >= self.config.parse.min_confidence]
                body = box.union(Box.bounding(sure)).clipped(w, h) if len(sure) else box
                regrown = square_window(body, margin, w, h, self.config.min_box_side_px)
                # Masked around the body's extent: masking around the detector box greyed the person's own legs
                # where another box covered them (panoptic 00_03/00006859 lost a person so). A neighbour the
                # extent reaches is refused by the ownership check below.
                again = self._run(img, regrown, body, others) if regrown is not None else None
                if again is None:
                    reason = "BlazePose found only part of a body in the box"
                    continue
                xy, vis, _ = again
                # The rest of a standing body lies above or below a box that holds part of it, not beside it.
                reach = self.config.regrown_box_margin * max(box.width, box.height)
                window, person_box = regrown, body
                region = Box(x0=region.x0, y0=box.y0 - reach, x1=region.x1, y1=box.y1 + reach)
            item = self._person(xy, vis, window, person_box, image, index)
            if isinstance(item, SkippedDetection):
                reason = item.reason
                continue
            # The joints' share against the detector box's region, never the re-grown box (which holds every kept
            # joint by construction); the body's centre against the body's extent, which a legs-only box is far from.
            problem = ownership_problem(item.xy(), item.conf(), region, others, 0.0, self.config.min_inside_share,
                                        body=person_box)
            if problem is None:
                return item
            reason = problem
        return SkippedDetection(image=image, index=index, reason=reason)

    def _run(self, img: np.ndarray, window: Window, own: Box, others: Sequence[Box]
             ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Landmarks [33,2] in image pixels, their visibility [33], and the share lying outside the window."""
        x0, y0, x1, y1 = window
        result = self._pose.process(masked_crop(img, window, own, others))
        if result.pose_landmarks is None:
            return None
        lm = result.pose_landmarks.landmark
        xy = np.array([[p.x * (x1 - x0) + x0, p.y * (y1 - y0) + y0] for p in lm])
        vis = np.array([p.visibility for p in lm])
        return xy, vis, float(1.0 - Box.of(window).contains(xy).mean())

    def _person(self, xy: np.ndarray, vis: np.ndarray, window: Window, box: Box, image: str, index: int
                ) -> PersonKeypoints | SkippedDetection:
        # Landmarks BlazePose extrapolates outside the crop are guesses: drop them.
        return make_person(
            xy, np.where(Box.of(window).contains(xy), vis, 0.0), skeleton.FROM_BLAZEPOSE33, source="blazepose33",
            image=image, index=index, config=self.config.parse, box=box,
        )

