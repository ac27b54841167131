"""Person maskers: an image in, a uint8 mask out (255 = person), dilated so feature points on the
person's outline are dropped too. Used to keep actors out of structure-from-motion."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Literal, Protocol

import cv2
import numpy as np
from pydantic import Field

from services.persons.detector import DetectorConfig, PersonBox, PersonDetector
from services.persons.segmentation import PersonSegmenter, SegmentationConfig, fill_box, segments_to_mask
from shared.stage_contract import StrictModel

if TYPE_CHECKING:
    from services.humans.keypoints.config import KeypointsConfig

MaskerName = Literal["none", "boxes", "segmentation", "people"]


class MaskerConfig(StrictModel):
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    dilation_px: int | None = Field(None, ge=0)  # fixed dilation; None: dilation_fraction of the diagonal
    dilation_fraction: float = Field(0.02, ge=0.0, le=0.5)

    def dilation_for(self, width: int, height: int) -> int:
        if self.dilation_px is not None:
            return self.dilation_px
        return int(round(self.dilation_fraction * math.hypot(width, height)))


class Masker(Protocol):
    def mask(self, image_rgb: np.ndarray) -> np.ndarray:
        """uint8 HxW mask of `image_rgb` (HxWx3 RGB uint8): 255 where a person is, 0 elsewhere."""
        ...


def dilate_mask(mask: np.ndarray, pixels: int) -> np.ndarray:
    """Grow the non-zero region by `pixels` (Euclidean) in every direction; 255 inside, 0 outside."""
    if pixels <= 0 or not mask.any():
        return np.where(mask > 0, 255, 0).astype(np.uint8)
    # A distance transform is exact and, for the ~40 px used on HD frames, ~2x faster than cv2.dilate.
    distance = cv2.distanceTransform(np.where(mask > 0, 0, 255).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return np.where(distance <= pixels, 255, 0).astype(np.uint8)


def boxes_mask(shape: tuple[int, int], boxes: list[PersonBox]) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    for box in boxes:
        fill_box(mask, box)
    return mask


def segmented_mask(segmenter: PersonSegmenter, image_rgb: np.ndarray, boxes: list[PersonBox],
                   config: MaskerConfig) -> np.ndarray:
    """The segmented person pixels inside `boxes` (the whole box where segmentation finds nothing), dilated."""
    height, width = image_rgb.shape[:2]
    seg = config.segmentation
    mask = segments_to_mask(segmenter.segment(image_rgb, boxes), (height, width), seg.threshold, seg.min_coverage)
    return dilate_mask(mask, config.dilation_for(width, height))


class NoMasker:
    """Masks nothing: for footage without people, or when masks come from elsewhere."""

    def mask(self, image_rgb: np.ndarray) -> np.ndarray:
        return np.zeros(image_rgb.shape[:2], np.uint8)


class BoxMasker:
    """Filled, dilated detector boxes: coarse but never misses a detected person's limbs."""

    def __init__(self, config: MaskerConfig | None = None) -> None:
        self.config = config or MaskerConfig()
        self.detector = PersonDetector(self.config.detector)

    def mask(self, image_rgb: np.ndarray) -> np.ndarray:
        height, width = image_rgb.shape[:2]
        mask = boxes_mask((height, width), self.detector.detect(image_rgb))
        return dilate_mask(mask, self.config.dilation_for(width, height))


class SegmentationMasker:
    """Segmented person pixels inside each detector box; the whole box where segmentation finds nothing."""

    def __init__(self, config: MaskerConfig | None = None) -> None:
        self.config = config or MaskerConfig()
        self.detector = PersonDetector(self.config.detector)
        self.segmenter = PersonSegmenter(self.config.segmentation)

    def mask(self, image_rgb: np.ndarray) -> np.ndarray:
        return segmented_mask(self.segmenter, image_rgb, self.detector.detect(image_rgb), self.config)

    def close(self) -> None:
        self.segmenter.close()


def build_masker(name: MaskerName, config: MaskerConfig | None = None, keypoints: KeypointsConfig | None = None) -> Masker:
    """The masker `name`; "people" runs the humans stage's keypoint front end with `keypoints` (default: its own
    defaults) to find the people whose pixels are segmented."""
    config = config or MaskerConfig()
    if name == "none":
        return NoMasker()
    if name == "boxes":
        return BoxMasker(config)
    if name == "segmentation":
        return SegmentationMasker(config)
    if name == "people":
        # MediaPipe and the humans package are imported only when this masker is used
        from services.humans.keypoints import config as keypoint_config
        from services.humans.keypoints.masker import PeopleMasker

        return PeopleMasker(config, keypoints or keypoint_config.KeypointsConfig())
    raise ValueError(f"unknown masker {name!r}: expected one of none, boxes, segmentation, people")
