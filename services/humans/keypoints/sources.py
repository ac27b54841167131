"""2D keypoints for the frames of an episode: detected on the stored frames, or precomputed files.

`detect`: person boxes from the SSDLite detector, plus (optionally) the box of the one person
BlazePose finds on the whole frame when no detector box covers it (the detector misses people in
unusual poses), then BlazePose per box. Duplicate detections of one person (two boxes on the same
body) are merged by keypoint similarity.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Protocol, Self

import cv2
import numpy as np
from pydantic import BaseModel

from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.crops import NEUTRAL_GREY, at_border, extent_problem, tile_grid
from services.humans.keypoints.io import parse_coco, parse_openpose, rescaled
from services.humans.keypoints.laterality import LateralityTrack
from services.humans.reid import keypoint_similarity
from services.persons.detector import PersonBox, containment
from services.persons.segmentation import BoxSegment, PersonSegmenter
from shared.contracts.boxes import Box, ScoredBox
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints, SkippedDetection
from shared.errors import InputError, MissingArtifact
from shared.paths import resolves_inside
from shared.stage_contract import StrictModel

if TYPE_CHECKING:
    from services.humans.keypoints.mediapipe import BlazePoseEstimator

FrameCheck = Callable[[int, str], None]  # called before each frame (index, image name): may raise to stop


class SourceFrame(BaseModel):
    """What is needed to find a frame's precomputed keypoints and put them in the frame's pixels."""

    image_name: str
    width: int
    height: int
    source: str | None = None  # the file in the episode folder the frame came from, when known
    is_image: bool = True


def openpose_candidates(root: Path, image_name: str) -> list[Path]:
    stem = PurePosixPath(image_name).with_suffix("")
    return [root / f"{stem}_keypoints.json", root / f"{stem}.json"]


def _source_scale(episode_dir: Path, frame: SourceFrame) -> tuple[float, float]:
    """Frame pixels per source-image pixel (ingest downscales large images); 1 when unknown."""
    if not frame.is_image or frame.source is None:
        return 1.0, 1.0
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(episode_dir / frame.source) as im:
            w, h = im.size
    except (OSError, UnidentifiedImageError):
        return 1.0, 1.0
    return frame.width / w, frame.height / h


def _tagged(frame: KeypointFrame, image_name: str, sx: float, sy: float) -> KeypointFrame:
    people = [p if (sx, sy) == (1.0, 1.0) else rescaled(p, sx, sy) for p in frame.people]
    people = [p.model_copy(update={"image": image_name}) for p in people]
    skipped = [s.model_copy(update={"image": image_name}) for s in frame.skipped]
    return KeypointFrame(image=image_name, people=people, skipped=skipped)


def _check_inside(path: Path, episode_dir: Path, what: str) -> None:
    if not resolves_inside(path, episode_dir):
        raise InputError(f"{what} links outside the episode folder: not read")


def precomputed_keypoints(
    conf: KeypointsConfig, episode_dir: Path | None, frames: Sequence[SourceFrame], warn: Callable[[str], None],
    check: FrameCheck | None = None,
) -> dict[str, KeypointFrame]:
    """OpenPose or COCO detections for `frames`, from the episode folder (see HumansStageConfig)."""
    if episode_dir is None:
        raise InputError(f"keypoints '{conf.source}' are read from the episode folder, which this run does not have")
    out: dict[str, KeypointFrame] = {}
    if conf.source == "openpose":
        root = episode_dir / conf.openpose_dir
        if not root.is_dir():
            raise MissingArtifact(f"no OpenPose folder '{conf.openpose_dir}' in the episode folder")
        _check_inside(root, episode_dir, f"OpenPose folder '{conf.openpose_dir}'")
        for k, frame in enumerate(frames):
            if check is not None:
                check(k, frame.image_name)
            path = next((p for p in openpose_candidates(root, frame.image_name) if p.is_file()), None)
            if path is not None and not resolves_inside(path, episode_dir):
                warn(f"the OpenPose file of frame {frame.image_name} links outside the episode folder: not read")
                path = None
            if path is None:
                warn(f"no OpenPose file for frame {frame.image_name}: no people there")
                out[frame.image_name] = KeypointFrame(image=frame.image_name)
                continue
            try:
                parsed = parse_openpose(path, layout=conf.openpose_layout, config=conf.parse, image=frame.image_name)
            except InputError as exc:
                warn(f"frame {frame.image_name}: {exc.message}; no people there")
                out[frame.image_name] = KeypointFrame(image=frame.image_name)
                continue
            out[frame.image_name] = _tagged(parsed, frame.image_name, *_source_scale(episode_dir, frame))
        return out
    path = episode_dir / conf.coco_file
    if not path.is_file():
        raise MissingArtifact(f"no COCO keypoint file '{conf.coco_file}' in the episode folder")
    _check_inside(path, episode_dir, f"COCO keypoint file '{conf.coco_file}'")
    parsed_frames = parse_coco(path, config=conf.parse)
    by_name = {f.image: f for f in parsed_frames}
    by_base: dict[str, list[KeypointFrame]] = {}
    for f in parsed_frames:
        by_base.setdefault(PurePosixPath(f.image).name, []).append(f)
    for k, frame in enumerate(frames):
        if check is not None:
            check(k, frame.image_name)
        found = by_name.get(frame.image_name)
        if found is None:
            same = by_base.get(PurePosixPath(frame.image_name).name, [])
            found = same[0] if len(same) == 1 else None
        if found is None:
            warn(f"the COCO file has no image for frame {frame.image_name}: no people there")
            out[frame.image_name] = KeypointFrame(image=frame.image_name)
            continue
        out[frame.image_name] = _tagged(found, frame.image_name, *_source_scale(episode_dir, frame))
    return out


SAME_PERSON = 0.7  # keypoint similarity of two detections of one body (`dedupe`, the border and track-gap passes)
PART_OF_BODY = 0.5  # a tile person's box lying this much inside a found person's is part of that body


class DetectionTiming(BaseModel):
    frames: int = 0
    boxes_s: float = 0.0
    pose_s: float = 0.0
    detector_boxes: int = 0
    blazepose_boxes: int = 0  # boxes added by the whole-frame BlazePose pass
    peel_runs: int = 0  # whole-frame BlazePose runs of the peel passes (see KeypointsConfig.peel_passes)
    peel_crops: int = 0  # people a peel pass found, checked again on their own crop (estimate_person)
    peel_people: int = 0  # people the peel passes added
    peel_s: float = 0.0  # of pose_s: the peel passes
    tile_runs: int = 0  # BlazePose runs on the tiles of KeypointsConfig.blazepose_tiles
    tile_people: int = 0  # people those tiles added
    tile_s: float = 0.0  # of pose_s: the tiles
    mask_check_s: float = 0.0  # of pose_s: the person-mask check (min_mask_share)
    border_tries: int = 0  # border boxes tried with the landmark model alone (blazepose.border_landmark_margins)
    border_people: int = 0  # people those tries added
    border_s: float = 0.0  # of pose_s: the border pass

    @property
    def per_frame_s(self) -> float:
        return (self.boxes_s + self.pose_s) / max(self.frames, 1)

    @classmethod
    def summed(cls, parts: Iterable[DetectionTiming]) -> DetectionTiming:
        """The timings of several detectors (one per worker) added up."""
        parts = list(parts)
        return cls(**{k: sum(getattr(p, k) for p in parts) for k in cls.model_fields})


class BoxDetector(Protocol):
    """Person boxes of an RGB frame, each with a score (services.persons.detector.PersonDetector)."""

    def detect(self, image_rgb: np.ndarray) -> Sequence[ScoredBox]: ...


class FrameBoxes(StrictModel):
    """The boxes BlazePose is run on for one frame (`KeypointDetector.boxes`)."""

    boxes: list[Box]  # detector boxes first (the confident ones, then the candidates), then BlazePose's
    n_detector: int
    n_confident: int
    added: list[PersonKeypoints]  # the whole-frame BlazePose people behind the boxes after the detector's
    whole: list[PersonKeypoints] | None  # BlazePose's people on the whole frame; None where not run
    border: list[Box] = []  # detector boxes at the border under the candidates' bar (`border_candidate_score`)


class KeypointDetector:
    """Person boxes + BlazePose per box (see the module docstring). Close it, or use `with`.

    Frames passed to `detect` one after another are taken as a sequence: the left/right check compares
    each detection with the previous frame's (laterality.py). Call `new_sequence()` between videos."""

    def __init__(self, conf: KeypointsConfig, timing: DetectionTiming | None = None,
                 detector: BoxDetector | None = None, pose: BlazePoseEstimator | None = None,
                 segmenter: PersonSegmenter | None = None) -> None:
        """`detector`, `pose` and `segmenter` default to the person detector `conf.box_detector` names, BlazePose
        and (where `conf.min_mask_share` asks) selfie segmentation, built from `conf`."""
        from services.humans.keypoints.mediapipe import BlazePoseEstimator

        self.conf = conf
        low = conf.box_score_threshold if conf.candidate_score_threshold is None else min(
            conf.box_score_threshold, conf.candidate_score_threshold)
        border = self._border_score(conf)
        self.detector = detector or _box_detector(conf, low if border is None else min(low, border), merge_floor=low)
        self.pose = pose or BlazePoseEstimator(conf.blazepose)
        self.segmenter = segmenter
        if segmenter is None and conf.min_mask_share > 0:
            from services.persons.segmentation import PersonSegmenter

            self.segmenter = PersonSegmenter(conf.segmentation)
        self.timing = timing or DetectionTiming()  # shared with a replacement instance (FreshOnFailure)
        self.laterality = LateralityTrack(conf.laterality)

    @staticmethod
    def _border_score(conf: KeypointsConfig) -> float | None:
        """The score from which border boxes are tried by the border pass alone; None where there are none."""
        return conf.border_candidate_score if conf.blazepose.border_landmark_margins else None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.pose.close()
        if self.segmenter is not None:
            self.segmenter.close()

    def new_sequence(self) -> None:
        self.laterality.new_sequence()

    def missed_frame(self) -> None:
        """A frame of the sequence that could not be read: the people seen before it are one frame older."""
        self.laterality.missed_frame()

    def boxes(self, rgb: np.ndarray) -> FrameBoxes:
        """Detector boxes (confident ones first, then the low-score candidates that BlazePose must
        confirm), plus the box of the whole-frame BlazePose person where no detector box covers it."""
        h, w = rgb.shape[:2]
        found = self.detector.detect(rgb)
        confident = [Box.of(b) for b in found if b.score >= self.conf.box_score_threshold]
        low = self.conf.candidate_score_threshold
        candidates = [Box.of(b) for b in found if b.score < self.conf.box_score_threshold and low is not None and b.score >= low]
        floor = self._border_score(self.conf)
        border = [Box.of(b) for b in found if floor is not None and floor <= b.score < self.conf.box_score_threshold
                  and (low is None or b.score < low) and at_border(Box.of(b), w, h, self.conf.blazepose.border_share * min(w, h))]
        boxes: list[Box] = confident + candidates
        n_detector = len(boxes)
        added: list[PersonKeypoints] = []
        whole: list[PersonKeypoints] | None = None
        if self.conf.blazepose_boxes:
            whole = self.pose.estimate(rgb, [Box(x0=0, y0=0, x1=w, y1=h)], person_boxes=False).people
            for p in whole:
                box = _joint_box(p, self.conf, w, h)
                if box.area > 0 and all(box.iou(b) < self.conf.box_overlap_iou for b in boxes[: len(confident)]):
                    boxes.append(box)
                    added.append(p.model_copy(update={"box": box, "index": len(boxes) - 1}))
        return FrameBoxes(boxes=boxes, n_detector=n_detector, n_confident=len(confident), added=added, whole=whole,
                          border=border)

    def detect(self, rgb: np.ndarray, image_name: str) -> KeypointFrame:
        """Keypoints of everyone found; a person's `index` is its box's position (detector boxes first, then the
        BlazePose box, then the tiles', the peel passes' and the border pass's low-score boxes' people: see `timing`).
        Every box that yields no kept person has a reason in `skipped`; left/right swaps are fixed (or the detection
        skipped) as `conf.laterality` says."""
        return self.detect_boxed(rgb, image_name)[0]

    def detect_boxed(self, rgb: np.ndarray, image_name: str) -> tuple[KeypointFrame, list[Box]]:
        """`detect`, and the box detector's boxes of the frame (confident and candidates, whether kept or not)."""
        frame, boxes = self.detect_alone(rgb, image_name)
        return self.laterality.fix(frame), boxes

    def detect_alone(self, rgb: np.ndarray, image_name: str) -> tuple[KeypointFrame, list[Box]]:
        """`detect_boxed` without the left/right check against the sequence's earlier frames: it depends on this
        frame alone, so frames may be detected in any order, or at once on several detectors, and then be passed
        to a `LateralityTrack` in order (services/humans/inputs.py)."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or min(rgb.shape[:2]) < 2:
            raise InputError(f"frame {image_name}: expected an HxWx3 uint8 RGB image, got {rgb.dtype} {rgb.shape}")
        t0 = time.perf_counter()
        found = self.boxes(rgb)
        boxes, n_detector = found.boxes, found.n_detector
        t1 = time.perf_counter()
        if self.conf.blazepose_box_keypoints == "whole_frame":
            frame = self.pose.estimate(rgb, boxes[:n_detector], image=image_name, others=boxes[n_detector:])
            frame.people += [p.model_copy(update={"image": image_name}) for p in found.added]
        else:
            frame = self.pose.estimate(rgb, boxes, image=image_name)
        frame = _confirm_candidates(frame, found.n_confident, n_detector, self.conf.candidate_min_score)
        frame = dedupe(frame)
        t2 = time.perf_counter()
        frame, tiled = self._tile_people(rgb, frame, len(boxes))
        t3 = time.perf_counter()
        frame = self._peel(rgb, frame, len(boxes) + tiled, found.whole)
        t4 = time.perf_counter()
        frame = self.on_person_masks(rgb, frame)
        t5 = time.perf_counter()
        frame = self._border_people(rgb, frame, boxes[:n_detector], found.border)
        self.timing.border_s += time.perf_counter() - t5
        self.timing.tile_s += t3 - t2
        self.timing.peel_s += t4 - t3
        self.timing.mask_check_s += t5 - t4
        self.timing.frames += 1
        self.timing.boxes_s += t1 - t0
        self.timing.pose_s += time.perf_counter() - t1
        self.timing.detector_boxes += n_detector
        self.timing.blazepose_boxes += len(boxes) - n_detector
        return frame, boxes[:n_detector]

    def on_person_masks(self, rgb: np.ndarray, frame: KeypointFrame, min_share: float | None = None) -> KeypointFrame:
        """The people whose joints lie on a person mask (`min_share`, default `conf.min_mask_share`); the others skipped
        with the share."""
        min_share = self.conf.min_mask_share if min_share is None else min_share
        if self.segmenter is None or self.conf.min_mask_share <= 0 or not frame.people:
            return frame
        kept, skipped = [], list(frame.skipped)
        for p in frame.people:
            segments = self.segmenter.segment(rgb, [PersonBox(x0=p.box.x0, y0=p.box.y0, x1=p.box.x1, y1=p.box.y1, score=1.0)])
            share = mask_share(p, segments[0], self.conf.segmentation.threshold) if segments else 0.0
            if share >= min_share:
                kept.append(p)
            else:
                skipped.append(SkippedDetection(image=frame.image, index=p.index,
                                                reason=f"only {100 * share:.0f}% of the keypoints on a person mask"))
        skipped.sort(key=lambda s: s.index)
        return frame.model_copy(update={"people": kept, "skipped": skipped})

    def _border_people(self, rgb: np.ndarray, frame: KeypointFrame, boxes: Sequence[Box], low: Sequence[Box] = ()
                       ) -> KeypointFrame:
        """The frame's detector `boxes` reaching the image border that yielded nobody, then the `low`-score border
        boxes no one was looked for in (indices after every other detection's), tried with the landmark model alone
        on windows padded past the border (`blazepose.border_landmark_margins`); a person found so is kept where
        confident (`candidate_min_score`), not on a person found before (`box_overlap_iou`, or the same keypoints) and
        on the person mask (`border_min_mask_share`), with the box's index."""
        conf = self.conf.blazepose
        if not conf.border_landmark_margins:
            return frame
        h, w = rgb.shape[:2]
        after = max([len(boxes) - 1] + [p.index for p in frame.people] + [s.index for s in frame.skipped]) + 1
        tried = [(i, b) for i, b in refused_boxes(frame, boxes) if at_border(b, w, h, conf.border_share * min(w, h))]
        tried += [(after + k, b) for k, b in enumerate(low)]
        people, skipped = list(frame.people), list(frame.skipped)
        for index, box in tried:
            taken = [_joint_box(p, self.conf, w, h) for p in people]
            if index >= after and self._on_found(box, taken):
                continue  # a low-score box on a person found
            self.timing.border_tries += 1
            found = self.pose.landmark_person(rgb, box, [p.box for p in people], conf.border_landmark_margins,
                                              image=frame.image, index=index, min_beyond=conf.border_min_beyond)
            if not isinstance(found, PersonKeypoints) or found.score < self.conf.candidate_min_score:
                continue
            joints = _joint_box(found, self.conf, w, h)
            if self._on_found(joints, taken) or any(keypoint_similarity(found, p) >= SAME_PERSON for p in people):
                continue
            one = self.on_person_masks(rgb, KeypointFrame(image=frame.image, people=[found]), self.conf.border_min_mask_share)
            if not one.people:
                continue
            people.append(one.people[0])
            skipped = [k for k in skipped if k.index != index]
            self.timing.border_people += 1
        people.sort(key=lambda q: q.index)
        return frame.model_copy(update={"people": people, "skipped": skipped})

    def _on_found(self, box: Box, taken: Sequence[Box]) -> bool:
        """Whether `box` lies on a person found (one of `taken`): overlapping one by `box_overlap_iou`, or lying half
        inside one (part of that body)."""
        return any(box.iou(t) >= self.conf.box_overlap_iou or containment(box, t) >= PART_OF_BODY for t in taken)

    def _tile_people(self, rgb: np.ndarray, frame: KeypointFrame, first_index: int) -> tuple[KeypointFrame, int]:
        """People on BlazePose's tiles (`conf.blazepose_tiles`), and how many were added: a tile's person is kept when
        confident, spanning `blazepose.min_extent_share` of the tile (not a small figure in a texture), its box not on
        a person found so far (overlapping one by `box_overlap_iou` or lying half inside one: part of that body), and
        found again on its own crop; indices from `first_index`."""
        if self.conf.blazepose_tiles <= 0:
            return frame, 0
        h, w = rgb.shape[:2]
        people = list(frame.people)
        taken = [_joint_box(p, self.conf, w, h) for p in people]
        side = round(self.conf.blazepose_tiles * min(h, w))
        if side < self.conf.blazepose.min_box_side_px:  # a tile BlazePose is not run on as a box either
            return frame, 0
        for window in tile_grid(w, h, side, self.conf.blazepose_tile_overlap):
            found = self.pose.estimate_window(rgb, window, image=frame.image)
            self.timing.tile_runs += 1
            if (found is None or found.score < self.conf.candidate_min_score
                    or extent_problem(found.xy(), found.conf(), Box.of(window), self.conf.blazepose.min_extent_share)):
                continue
            box = _joint_box(found, self.conf, w, h)
            if box.area <= 0 or self._on_found(box, taken):
                continue
            index = first_index + len(people) - len(frame.people)
            again = self.pose.estimate_person(rgb, box, taken, image=frame.image, index=index)
            if (not isinstance(again, PersonKeypoints) or again.score < self.conf.candidate_min_score
                    or keypoint_similarity(again, found) < self.conf.peel_min_similarity):
                continue
            people.append(again)
            taken.append(_joint_box(again, self.conf, w, h))
            self.timing.tile_people += 1
        return frame.model_copy(update={"people": people}), len(people) - len(frame.people)

    def _peel(self, rgb: np.ndarray, frame: KeypointFrame, first_index: int,
              whole: list[PersonKeypoints] | None = None) -> KeypointFrame:
        """People no box found: BlazePose on the whole frame with everyone found so far masked grey, up
        to `peel_passes` times; a person found so is kept when confident, not on a found one, and found
        again on its own crop. `whole`: BlazePose's people on the unmasked frame, when already run."""
        h, w = rgb.shape[:2]
        people = list(frame.people)
        for k in range(self.conf.peel_passes):
            if k == 0 and not people and whole is not None:
                found = whole  # nobody to mask: the frame `boxes()` already ran BlazePose on
            else:
                masked = rgb.copy()  # boxes filled in place: a frame-wide np.where cost ~0.1 s CPU per pass at 1920x2160
                for p in people:
                    masked[_joint_box(p, self.conf, w, h).pixel_slices((0, 0, w, h))] = NEUTRAL_GREY
                found = self.pose.estimate(masked, [Box(x0=0, y0=0, x1=w, y1=h)], image=frame.image,
                                           person_boxes=False).people
                self.timing.peel_runs += 1
            if not found or found[0].score < self.conf.candidate_min_score:
                break
            box = _joint_box(found[0], self.conf, w, h)
            others = [_joint_box(p, self.conf, w, h) for p in people]
            if box.area <= 0 or any(box.iou(o) >= self.conf.box_overlap_iou for o in others):
                break
            # Confirmed by BlazePose on the person's own crop (a whole-frame pass on a frame mostly grey
            # can see a body in clutter): the same body again, confidently.
            again = self.pose.estimate_person(rgb, box, others, image=frame.image, index=first_index + k)
            self.timing.peel_crops += 1
            if (not isinstance(again, PersonKeypoints) or again.score < self.conf.candidate_min_score
                    or keypoint_similarity(again, found[0]) < self.conf.peel_min_similarity):
                break
            people.append(again)
            self.timing.peel_people += 1
        return frame.model_copy(update={"people": people})


def refused_boxes(frame: KeypointFrame, boxes: Sequence[Box]) -> list[tuple[int, Box]]:
    """The frame's detector boxes (`boxes`, in detection-index order) that yielded nobody, with their index."""
    refused = {s.index for s in frame.skipped} - {p.index for p in frame.people}
    return [(i, b) for i, b in enumerate(boxes) if i in refused]


def mask_share(person: PersonKeypoints, segment: BoxSegment, threshold: float) -> float:
    """The share of the person's seen joints lying on the segment's person mask (joints outside its window: off)."""
    seen = person.xy()[person.conf() > 0]
    if not len(seen):
        return 0.0
    x0, y0, x1, y1 = segment.window
    col, row = np.floor(seen[:, 0]).astype(int) - x0, np.floor(seen[:, 1]).astype(int) - y0
    inside = (col >= 0) & (col < x1 - x0) & (row >= 0) & (row < y1 - y0)
    on = np.zeros(len(seen), bool)
    on[inside] = segment.soft[row[inside], col[inside]] >= threshold
    return float(on.mean())


def _box_detector(conf: KeypointsConfig, score_threshold: float, merge_floor: float | None = None) -> BoxDetector:
    """The person-box detector `conf.box_detector` names, keeping boxes from `score_threshold`; the boxes under
    `merge_floor` never displace one over it (YOLOv8's NMS goes by score already)."""
    if conf.box_detector == "yolov8":
        from services.persons.yolo_detector import YoloPersonDetector

        return YoloPersonDetector(conf.yolo.model_copy(update={"score_threshold": score_threshold}))
    from services.persons.detector import PersonDetector

    floor = conf.detector.merge_floor if conf.detector.merge_floor is not None else merge_floor
    return PersonDetector(conf.detector.model_copy(update={"score_threshold": score_threshold, "merge_floor": floor}))


def _joint_box(person: PersonKeypoints, conf: KeypointsConfig, w: int, h: int) -> Box:
    """The box of the person's confident joints, grown by 10 % of its larger side, inside the image."""
    return Box.bounding(person.xy()[person.conf() >= conf.parse.min_confidence]).grown(0.1).clipped(w, h)


def _confirm_candidates(frame: KeypointFrame, first: int, end: int, min_score: float) -> KeypointFrame:
    """Low-score detector boxes (indices first..end-1) are kept only when BlazePose found a confident
    person in them (mean landmark visibility >= `min_score`)."""
    kept, skipped = [], list(frame.skipped)
    for p in frame.people:
        if first <= p.index < end and p.score < min_score:
            skipped.append(SkippedDetection(image=frame.image, index=p.index,
                                            reason=f"low-score box not confirmed by BlazePose (score {p.score:.2f})"))
        else:
            kept.append(p)
    skipped.sort(key=lambda s: s.index)
    return frame.model_copy(update={"people": kept, "skipped": skipped})


def dedupe(frame: KeypointFrame, similarity: float = SAME_PERSON) -> KeypointFrame:
    """Drop a detection whose keypoints match a higher-scoring one's (two boxes on one body)."""
    kept: list[PersonKeypoints] = []
    skipped = list(frame.skipped)
    for p in sorted(frame.people, key=lambda q: -q.score):
        twin = next((q for q in kept if keypoint_similarity(p, q) >= similarity), None)
        if twin is None:
            kept.append(p)
        else:
            skipped.append(SkippedDetection(image=frame.image, index=p.index,
                                            reason=f"same person as detection {twin.index}"))
    kept.sort(key=lambda q: q.index)
    skipped.sort(key=lambda s: s.index)
    return frame.model_copy(update={"people": kept, "skipped": skipped})


def decode_rgb(data: bytes, image_name: str) -> np.ndarray:
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if img is None:
        raise InputError(f"frame {image_name} could not be decoded")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
