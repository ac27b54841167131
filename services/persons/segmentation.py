"""Person pixels inside detector boxes, from MediaPipe selfie segmentation run on each box crop."""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from services.persons.detector import PersonBox
from shared.contracts.boxes import Box
from shared.stage_contract import StrictModel


class SegmentationConfig(StrictModel):
    threshold: float = Field(0.5, gt=0.0, lt=1.0)  # on the soft mask
    # The crop is the box grown by this fraction of its size on each side, so arms and feet just
    # outside the box are kept; person pixels are only accepted inside this crop.
    box_margin: float = Field(0.15, ge=0.0, le=1.0)
    model_selection: Literal[0, 1] = 0  # 0 = general (256x256), 1 = landscape (144x256)
    # Below this fraction of the box covered, segmentation is taken to have failed on that box.
    min_coverage: float = Field(0.05, ge=0.0, le=1.0)


class BoxSegment(BaseModel):
    """Segmentation of one box: `soft` covers the crop window (x0, y0, x1, y1) of the image."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    box: PersonBox
    window: tuple[int, int, int, int]
    soft: np.ndarray  # float32 in [0, 1], shape (y1 - y0, x1 - x0)
    coverage: float  # fraction of the box's own pixels above threshold

    def binary(self, threshold: float) -> np.ndarray:
        return self.soft >= threshold


def crop_window(box: PersonBox, margin: float, width: int, height: int) -> tuple[int, int, int, int]:
    return box.grown(margin, per_axis=True).pixel_bounds(width, height)


class PersonSegmenter:
    """Runs selfie segmentation per box. The MediaPipe graph is built on first use, once per instance."""

    def __init__(self, config: SegmentationConfig | None = None) -> None:
        self.config = config or SegmentationConfig()
        self._model: Any = None

    def _load(self) -> Any:
        if self._model is None:
            from mediapipe.python.solutions import selfie_segmentation  # slow import: only when used

            from services.persons.recovery import denormals_kept

            with denormals_kept():  # built in a thread flushing denormals, the graph would never run
                self._model = selfie_segmentation.SelfieSegmentation(model_selection=self.config.model_selection)
        return self._model

    def close(self) -> None:
        if self._model is not None:
            self._model.close()
            self._model = None

    def __enter__(self) -> PersonSegmenter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def segment(self, image_rgb: np.ndarray, boxes: list[PersonBox]) -> list[BoxSegment]:
        height, width = image_rgb.shape[:2]
        segments = []
        for box in boxes:
            window = crop_window(box, self.config.box_margin, width, height)
            x0, y0, x1, y1 = window
            if x1 - x0 < 2 or y1 - y0 < 2:
                continue
            crop = np.ascontiguousarray(image_rgb[y0:y1, x0:x1])
            soft = self._load().process(crop).segmentation_mask
            soft = np.zeros(crop.shape[:2], np.float32) if soft is None else np.asarray(soft, np.float32)
            segments.append(BoxSegment(box=box, window=window, soft=soft, coverage=self._coverage(box, window, soft)))
        return segments

    def _coverage(self, box: PersonBox, window: tuple[int, int, int, int], soft: np.ndarray) -> float:
        inside = soft[box.pixel_slices(window)]
        return float((inside >= self.config.threshold).mean()) if inside.size else 0.0


def segments_to_mask(
    segments: list[BoxSegment], shape: tuple[int, int], threshold: float, min_coverage: float
) -> np.ndarray:
    """uint8 mask (255 = person): segmented pixels per crop; the whole box where segmentation failed."""
    mask = np.zeros(shape, np.uint8)
    for seg in segments:
        if seg.coverage < min_coverage:
            fill_box(mask, seg.box)
            continue
        x0, y0, x1, y1 = seg.window
        mask[y0:y1, x0:x1][seg.binary(threshold)] = 255
    return mask


def fill_box(mask: np.ndarray, box: Box) -> None:
    height, width = mask.shape[:2]
    mask[box.pixel_slices((0, 0, width, height))] = 255
