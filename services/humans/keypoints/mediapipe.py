"""2D keypoints with MediaPipe BlazePose, one person crop at a time, mapped to the 23-joint skeleton.

BlazePose is single-person, so people are found first (any detector: pass its boxes) and each box,
grown by a margin and squared, with the other boxes masked out (crops.py), is run through `mp.solutions.pose` (model_complexity=1,
static_image_mode=True: the variant whose model ships in the mediapipe 0.10.21 wheel, offline). Where it finds no
one (its person detector needs a face), the same landmark model alone is run on a wider window around the box
(`LandmarkModelGraph`, `MediapipeConfig.landmark_margins`).
Landmark visibility becomes the joint confidence; BlazePose has no small toe (confidence 0) and its
foot_index stands for the big toe.
"""

from __future__ import annotations

from collections.abc import Sequence
from types import SimpleNamespace
from typing import Any, Protocol, Self

import numpy as np

from services.humans import skeleton
from services.humans.keypoints.config import MediapipeConfig
from services.humans.keypoints.crops import (
    Window,
    centred_window,
    extent_problem,
    masked_crop,
    ownership_problem,
    padded_crop,
    square_window,
)
from services.humans.keypoints.io import make_person
from shared.contracts.boxes import Box
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints, SkippedDetection
from shared.errors import InputError, StageNotAvailable


_SKELETON_LANDMARKS = [i for i in skeleton.FROM_BLAZEPOSE33 if i >= 0]  # BlazePose's landmarks the skeleton keeps


class PoseGraph(Protocol):
    """What is used of `mp.solutions.pose.Pose`: `process(rgb)` gives an object whose `pose_landmarks` is None
    or has 33 `landmark`s with x, y (fractions of the image) and visibility."""

    def process(self, image: np.ndarray) -> Any: ...

    def close(self) -> None: ...


_LANDMARK_GRAPH = """
input_stream: "image"
input_stream: "roi"
output_stream: "landmarks"
input_side_packet: "model_complexity"
input_side_packet: "enable_segmentation"
node {
  calculator: "PoseLandmarkByRoiCpu"
  input_stream: "IMAGE:image"
  input_stream: "ROI:roi"
  output_stream: "LANDMARKS:landmarks"
  input_side_packet: "MODEL_COMPLEXITY:model_complexity"
  input_side_packet: "ENABLE_SEGMENTATION:enable_segmentation"
}
"""


class LandmarkModelGraph:
    """BlazePose's landmark model (complexity 1) on the whole of a square image, without the person detector that
    `mp.solutions.pose` runs first: MediaPipe's own `PoseLandmarkByRoiCpu` subgraph given the whole image as the
    region. It answers None where its pose-presence flag is under 0.5. A `PoseGraph`."""

    def __init__(self) -> None:
        from mediapipe.framework.formats import rect_pb2
        from mediapipe.python.solution_base import SolutionBase

        self._graph: Any = SolutionBase(graph_config=_LANDMARK_GRAPH, outputs=["landmarks"],
                                        side_inputs={"model_complexity": 1, "enable_segmentation": False})
        self._whole = rect_pb2.NormalizedRect(x_center=0.5, y_center=0.5, width=1.0, height=1.0, rotation=0.0)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def process(self, image: np.ndarray) -> Any:
        out = self._graph.process({"image": image, "roi": self._whole})
        return SimpleNamespace(pose_landmarks=out.landmarks)

    def close(self) -> None:
        if self._graph is not None:
            self._graph.close()
            self._graph = None


class BlazePoseEstimator:
    """Owns one `mp.solutions.pose.Pose` graph (or the `graph` given) and, where `config.landmark_margins` asks, a
    `LandmarkModelGraph` (or the `landmarks` given; none by default beside a given `graph`); use as a context
    manager or call `close()`."""

    def __init__(self, config: MediapipeConfig | None = None, graph: PoseGraph | None = None,
                 landmarks: PoseGraph | None = None) -> None:
        self.config = config or MediapipeConfig()
        self._landmarks: PoseGraph | None = landmarks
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
        if landmarks is None and (self.config.landmark_margins or self.config.border_landmark_margins):
            self._landmarks = LandmarkModelGraph()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for graph in (self._pose, self._landmarks):
            if graph is not None:
                graph.close()
        self._pose = self._landmarks = None

    def estimate(self, image_rgb: np.ndarray, boxes: Sequence[Any], image: str = "",
                 others: Sequence[Any] = (), person_boxes: bool = True) -> KeypointFrame:
        """Keypoints for each box of an RGB uint8 image [H,W,3]. Boxes are `Box`, objects with
        x0/y0/x1/y1 (e.g. services.persons' PersonBox) or (x0, y0, x1, y1) tuples. Each box's crop has
        the other boxes (and `others`: people found but not asked for) masked out (see crops.py).
        `person_boxes`: whether the boxes are people's (False: the whole frame), see `estimate_person`."""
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
            item = self.estimate_person(img, box, rest, image=image, index=index, one_person=person_boxes)
            (frame.people if isinstance(item, PersonKeypoints) else frame.skipped).append(item)
        return frame

    def estimate_person(self, img: np.ndarray, box: Box, others: Sequence[Box], image: str = "", index: int = 0,
                        one_person: bool = True) -> PersonKeypoints | SkippedDetection:
        """The box's own person: each crop margin in turn (others masked), re-grown to the landmarks'
        extent when they spill out of the crop, then the landmark model alone at each of
        `config.landmark_margins`, until the keypoints pass the ownership check. `one_person` False (the box
        is a whole frame, not one person's): no joints' extent check and no landmark model alone."""
        h, w = img.shape[:2]
        reason = "box too small or outside the image"
        runs: dict[Window, tuple[np.ndarray, np.ndarray, float] | None] = {}
        for margin in self.config.crop_margins:
            window = square_window(box, margin, w, h, self.config.min_box_side_px)
            if window is None:
                continue
            if window not in runs:  # the same window again (a box filling the image at each margin): its answer
                runs[window] = self._run(img, window, box, others)
            found = runs[window]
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
                window, person_box, region = regrown, body, self._reach(box)
            item = self._owned(self._person(xy, vis, window, person_box, image, index), box, region, person_box, others,
                               extent=one_person)
            if isinstance(item, PersonKeypoints):
                return item
            reason = item.reason
        if one_person and self.config.landmark_margins:
            item = self.landmark_person(img, box, others, self.config.landmark_margins, image=image, index=index)
            if isinstance(item, PersonKeypoints):
                return item
            reason = item.reason if item is not None else reason
        return SkippedDetection(image=image, index=index, reason=reason)

    def landmark_person(self, img: np.ndarray, box: Box, others: Sequence[Box], margins: Sequence[float],
                        image: str = "", index: int = 0, min_beyond: int = 0) -> PersonKeypoints | SkippedDetection | None:
        """The box's own person from the landmark model alone, on a square window around the box grown by each of
        `margins` in turn (grey past the image border), until the keypoints pass the ownership check and at least
        `min_beyond` of the skeleton's joints lie past the image border (a body cut by it); None where no window was
        tried (too small, or no landmark model)."""
        if self._landmarks is None:  # a given pose graph and no landmark model
            return None
        h, w = img.shape[:2]
        item: PersonKeypoints | SkippedDetection | None = None
        for margin in margins:
            # No face for BlazePose's detector to find (a back view, a head cut by the frame): the landmark model
            # alone, on a window the box's body may fill only part of (so joints may reach above or below it).
            window = centred_window(box, margin, self.config.min_box_side_px)
            if window is None:
                continue
            found = self._run(img, window, box, others, self._landmarks)
            if found is None:
                item = SkippedDetection(image=image, index=index, reason="BlazePose found no person in the box")
                continue
            xy, vis, _ = found
            beyond = int((~Box(x0=0, y0=0, x1=w, y1=h).contains(xy[_SKELETON_LANDMARKS])).sum())
            if beyond < min_beyond:
                item = SkippedDetection(image=image, index=index, reason=(
                    f"a body fitted whole inside the frame ({beyond} joints past the border): not one it cuts"))
                continue
            inside = Box.of(window).clipped(w, h).pixel_bounds(w, h)
            item = self._owned(self._person(xy, vis, inside, box, image, index), box, self._reach(box), box, others)
            if isinstance(item, PersonKeypoints):
                return item
        return item

    def estimate_window(self, img: np.ndarray, window: Window, image: str = "", index: int = 0
                        ) -> PersonKeypoints | None:
        """The one person BlazePose finds in the window (inside the image), with no ownership check; None where none
        is found or too few joints are seen inside the window."""
        found = self._run(img, window, Box.of(window), [])
        if found is None:
            return None
        item = self._person(found[0], found[1], window, Box.of(window), image, index)
        return item if isinstance(item, PersonKeypoints) else None

    def _reach(self, box: Box) -> Box:
        """Where the joints of a body the box holds part of may lie: `own_box_margin` sideways, `regrown_box_margin`
        of the box's larger side above and below."""
        region, reach = box.grown(self.config.own_box_margin), self.config.regrown_box_margin * max(box.width, box.height)
        return Box(x0=region.x0, y0=box.y0 - reach, x1=region.x1, y1=box.y1 + reach)

    def _owned(self, item: PersonKeypoints | SkippedDetection, box: Box, region: Box, body: Box,
               others: Sequence[Box], extent: bool = True) -> PersonKeypoints | SkippedDetection:
        """`item` when its keypoints are the box's person, else why not: the joints' share against the detector
        box's `region` (never a re-grown box, which holds every kept joint by construction), the body's centre
        against the body's extent `body` (which a legs-only box is far from), the joints' extent against the box
        (`extent`: the box is one person's)."""
        if isinstance(item, SkippedDetection):
            return item
        problem = ownership_problem(item.xy(), item.conf(), region, others, 0.0, self.config.min_inside_share, body=body)
        if problem is None and extent:
            problem = extent_problem(item.xy(), item.conf(), box, self.config.min_extent_share)
        return item if problem is None else SkippedDetection(image=item.image, index=item.index, reason=problem)

    def _run(self, img: np.ndarray, window: Window, own: Box, others: Sequence[Box], graph: PoseGraph | None = None
             ) -> tuple[np.ndarray, np.ndarray, float] | None:
        """Landmarks [33,2] in image pixels, their visibility [33], and the share lying outside the window, from
        `graph` (default: the pose graph) on the window (grey outside the image)."""
        x0, y0, x1, y1 = window
        h, w = img.shape[:2]
        inside = x0 >= 0 and y0 >= 0 and x1 <= w and y1 <= h
        crop = masked_crop(img, window, own, others) if inside else padded_crop(img, window, own, others)
        result = (graph or self._pose).process(crop)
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

