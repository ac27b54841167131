"""Re-identification at a shot change without 3D: the baselines the paper's re-ID table compares against.

* appearance: an HSV colour histogram of each person's box (the inner part, less background), Bhattacharyya
  distance between the two frames' histograms, Hungarian assignment with a no-match threshold;
* 2D position: where the person stands in the picture (box centre, in units of the image width) and how big
  they are (box height over image height), Hungarian on that distance with a no-match threshold.

Both use the same assignment as the product (`services.humans.reid.match`: leaving a person unmatched costs half
the threshold on each side), so only the cost differs from ours."""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from pydantic import Field

from services.humans.reid import match
from shared.contracts.boxes import Box
from shared.stage_contract import StrictModel


class AppearanceBaselineConfig(StrictModel):
    bins: tuple[int, int, int] = (12, 6, 4)  # hue, saturation, value
    inner: float = Field(0.6, gt=0.0, le=1.0)  # share of the box's width and height kept, centred
    threshold: float = Field(0.5, gt=0.0, le=1.0)  # Bhattacharyya distance above which two boxes are two people


class PositionBaselineConfig(StrictModel):
    size_weight: float = Field(1.0, ge=0.0)  # weight of the box-height difference beside the centre distance
    threshold: float = Field(0.25, gt=0.0)  # cost (image widths) above which two boxes are two people


def box_histogram(rgb: np.ndarray, box: Box, config: AppearanceBaselineConfig | None = None) -> np.ndarray:
    """Normalised HSV histogram (float32, sums to 1) of the inner part of `box` in an RGB uint8 image; all zeros
    where the box holds no pixel."""
    cfg = config or AppearanceBaselineConfig()
    h, w = rgb.shape[:2]
    cx, cy = (box.x0 + box.x1) / 2, (box.y0 + box.y1) / 2
    hw, hh = cfg.inner * (box.x1 - box.x0) / 2, cfg.inner * (box.y1 - box.y0) / 2
    x0, x1 = int(np.clip(np.floor(cx - hw), 0, w)), int(np.clip(np.ceil(cx + hw), 0, w))
    y0, y1 = int(np.clip(np.floor(cy - hh), 0, h)), int(np.clip(np.ceil(cy + hh), 0, h))
    hist = np.zeros(int(np.prod(cfg.bins)), np.float32)
    if x1 <= x0 or y1 <= y0:
        return hist
    hsv = cv2.cvtColor(np.ascontiguousarray(rgb[y0:y1, x0:x1]), cv2.COLOR_RGB2HSV)
    hist = cv2.calcHist([hsv], [0, 1, 2], None, list(cfg.bins), [0, 180, 0, 256, 0, 256]).ravel()
    return (hist / max(float(hist.sum()), 1.0)).astype(np.float32)


def appearance_cost(rgb_a: np.ndarray, boxes_a: Sequence[Box], rgb_b: np.ndarray, boxes_b: Sequence[Box],
                    config: AppearanceBaselineConfig | None = None) -> np.ndarray:
    """[M,N] Bhattacharyya distances (0 same colours, 1 disjoint) between the boxes' histograms."""
    ha = [box_histogram(rgb_a, b, config) for b in boxes_a]
    hb = [box_histogram(rgb_b, b, config) for b in boxes_b]
    cost = np.ones((len(ha), len(hb)))
    for i, x in enumerate(ha):
        for j, y in enumerate(hb):
            if x.sum() > 0 and y.sum() > 0:
                cost[i, j] = cv2.compareHist(x, y, cv2.HISTCMP_BHATTACHARYYA)
    return cost


def position_cost(boxes_a: Sequence[Box], size_a: tuple[int, int], boxes_b: Sequence[Box], size_b: tuple[int, int],
                  config: PositionBaselineConfig | None = None) -> np.ndarray:
    """[M,N] distance of the box centres (each in its image's widths) plus `size_weight` times the difference of
    the box heights (each over its image's height); `size_*` (width, height)."""
    cfg = config or PositionBaselineConfig()

    def describe(boxes: Sequence[Box], size: tuple[int, int]) -> np.ndarray:
        w, h = size
        return np.array([[(b.x0 + b.x1) / 2 / w, (b.y0 + b.y1) / 2 / w, (b.y1 - b.y0) / h] for b in boxes]
                        ).reshape(-1, 3)

    a, b = describe(boxes_a, size_a), describe(boxes_b, size_b)
    centre = np.linalg.norm(a[:, None, :2] - b[None, :, :2], axis=-1)
    return centre + cfg.size_weight * np.abs(a[:, None, 2] - b[None, :, 2])


def assign(cost: np.ndarray, threshold: float) -> list[tuple[int, int]]:
    """(i, j) pairs of the product's assignment with a no-match threshold."""
    return [(m.i, m.j) for m in match(cost, threshold)]
