"""Per-person crops for a single-person pose model on a multi-person frame, and the check that a crop's
keypoints belong to the person the crop was made for.

A crop is a square window around one person box; the other detected people's regions inside it (their
boxes, less the own box, which holds the wanted person) are filled with a neutral grey, so a window
holding two people shows the model one. The keypoints found are then checked against the own box: most
of them inside the box grown by a margin, and the body's centre nearer the own box than any other
person's box. A crop that fails is tried again at the next margin (see `MediapipeConfig.crop_margins`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from services.humans import skeleton
from shared.contracts.boxes import Box

NEUTRAL_GREY = 127
Window = tuple[int, int, int, int]  # x0, y0, x1, y1 (pixels, x1/y1 exclusive)


def square_window(box: Box, margin: float, w: int, h: int, min_side: float) -> Window | None:
    """The box grown by `margin` of its larger side on each side, squared, clipped to the image; None when
    too small."""
    side = max(box.width, box.height) * (1 + 2 * margin)
    if side < min_side:
        return None
    cx, cy = 0.5 * (box.x0 + box.x1), 0.5 * (box.y0 + box.y1)
    x0, y0, x1, y1 = Box(x0=cx - side / 2, y0=cy - side / 2, x1=cx + side / 2, y1=cy + side / 2).pixel_bounds(w, h)
    if x1 - x0 < min_side or y1 - y0 < min_side:
        return None
    return x0, y0, x1, y1


def at_border(box: Box, w: int, h: int, within: float) -> bool:
    """Whether the box reaches an edge of the w x h image (to `within` pixels)."""
    return box.x0 <= within or box.y0 <= within or box.x1 >= w - within or box.y1 >= h - within


def tile_grid(w: int, h: int, side: int, overlap: float) -> list[Window]:
    """Square windows of `side` (at most the image's shorter side) covering the image, neighbours overlapping by
    at least `overlap` of the side."""
    side = min(side, w, h)
    if side < 1:
        return []
    step = max(side * (1 - overlap), 1.0)
    starts = [np.unique(np.linspace(0, n - side, max(1, math.ceil((n - side) / step) + 1)).round().astype(int))
              for n in (w, h)]
    return [(int(x), int(y), int(x) + side, int(y) + side) for y in starts[1] for x in starts[0]]


def centred_window(box: Box, margin: float, min_side: float) -> Window | None:
    """The square around the box grown by `margin` of its larger side on each side, not clipped to the image (see
    `padded_crop`); None when too small."""
    side = max(box.width, box.height) * (1 + 2 * margin)
    if side < min_side:
        return None
    x0, y0 = math.floor(0.5 * (box.x0 + box.x1 - side)), math.floor(0.5 * (box.y0 + box.y1 - side))
    return x0, y0, x0 + math.ceil(side), y0 + math.ceil(side)


def padded_crop(image: np.ndarray, window: Window, own: Box, others: Sequence[Box]) -> np.ndarray:
    """`masked_crop` of a window that may reach outside the image: the outside is filled neutral grey."""
    h, w = image.shape[:2]
    x0, y0, x1, y1 = window
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    out = np.full((y1 - y0, x1 - x0, 3), NEUTRAL_GREY, np.uint8)
    if ix1 > ix0 and iy1 > iy0:
        out[iy0 - y0:iy1 - y0, ix0 - x0:ix1 - x0] = masked_crop(image, (ix0, iy0, ix1, iy1), own, others)
    return out


def masked_crop(image: np.ndarray, window: Window, own: Box, others: Sequence[Box]) -> np.ndarray:
    """The window of `image` with every other person's box, outside the own box, filled neutral grey (a copy, but
    the image itself where the window is all of a contiguous image and nothing is masked: the pose model copies
    what it is given, and a 1920x2160 frame's copy cost ~2.5 % of its keypoint time, three whole-frame runs a frame)."""
    x0, y0, x1, y1 = window
    if not others and (x0, y0, x1, y1) == (0, 0, image.shape[1], image.shape[0]) and image.flags.c_contiguous:
        return image
    source = image[y0:y1, x0:x1]
    crop = np.array(source, dtype=np.uint8, copy=True)
    if not others:
        return crop
    for other in others:  # rectangles filled, then the own box put back: a boolean mask took ~4x longer
        crop[other.pixel_slices(window)] = NEUTRAL_GREY
    own_rows, own_cols = own.pixel_slices(window)
    crop[own_rows, own_cols] = source[own_rows, own_cols]
    return crop


def body_centre(xy: np.ndarray, conf: np.ndarray) -> np.ndarray | None:
    """Mean of the seen torso joints (else of every seen joint); None when nothing is seen."""
    torso = [j for j in skeleton.TORSO if conf[j] > 0]
    seen = torso if len(torso) >= 2 else list(np.flatnonzero(conf > 0))
    return xy[seen].mean(0) if seen else None


def ownership_problem(
    xy: np.ndarray, conf: np.ndarray, own: Box, others: Sequence[Box], margin: float, min_inside: float,
    body: Box | None = None,
) -> str | None:
    """Why the keypoints (`xy` [J,2], `conf` [J], 0 = unseen) are not the own box's person, or None.

    Fails when under `min_inside` of the seen joints lie in the own box grown by `margin`, or when the
    body's centre is nearer another box's centre than the own one's (`body`, the own person's whole extent
    where the own box holds part of it; distances in units of each box's larger side, so a small box behind
    a large one is not favoured)."""
    seen = conf > 0
    if not seen.any():
        return "no joint seen"
    share = float(own.grown(margin).contains(xy[seen]).mean())
    if share < min_inside:
        return f"only {100 * share:.0f}% of the keypoints inside the person's box"
    centre = body_centre(xy, conf)
    own_d = _box_distance(centre, body or own)
    for other in others:
        if _box_distance(centre, other) < own_d and other.contains(centre)[0]:
            return "the keypoints are centred on another person's box"
    return None


def extent_problem(xy: np.ndarray, conf: np.ndarray, box: Box, min_share: float) -> str | None:
    """Why the seen joints are too small a figure for `box` (their extent under `min_share` of its larger side), or
    None."""
    seen = conf > 0
    if not seen.any():
        return "no joint seen"
    found = Box.bounding(xy[seen])
    share = max(found.width, found.height) / max(box.width, box.height, 1.0)
    if share < min_share:
        return f"the keypoints span only {100 * share:.0f}% of the person's box"
    return None


def _box_distance(point: np.ndarray, box: Box) -> float:
    return float(np.linalg.norm(point - box.centre) / max(box.width, box.height, 1.0))
