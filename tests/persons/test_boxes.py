"""The box helpers every stage uses: growing, clipping, containing, and the pixels a box touches."""

from __future__ import annotations

import numpy as np
import pytest

from shared.contracts.boxes import Box, ScoredBox


def test_grown_by_the_larger_side_or_per_axis():
    box = Box(x0=10, y0=20, x1=30, y1=60)  # 20 wide, 40 tall
    assert box.grown(0.25) == Box(x0=0, y0=10, x1=40, y1=70)
    assert box.grown(0.25, per_axis=True) == Box(x0=5, y0=10, x1=35, y1=70)
    scored = ScoredBox(x0=0, y0=0, x1=10, y1=10, score=0.5)
    assert type(scored.grown(0.1)) is Box


def test_clipped_to_the_image_even_when_outside_it():
    assert Box(x0=-5, y0=-1, x1=50, y1=8).clipped(40, 30) == Box(x0=0, y0=0, x1=40, y1=8)
    outside = Box(x0=50, y0=40, x1=60, y1=45).clipped(40, 30)
    assert outside.area == 0 and outside.x0 == 40 and outside.y1 == 30


def test_contains_includes_the_edges():
    box = Box(x0=0, y0=0, x1=10, y1=5)
    xy = np.array([[0, 0], [10, 5], [5, 2], [10.01, 2], [5, -0.01]])
    assert box.contains(xy).tolist() == [True, True, True, False, False]


def test_bounding_and_union():
    assert Box.bounding(np.array([[3, 4], [1, 9], [2, 2]])) == Box(x0=1, y0=2, x1=3, y1=9)
    assert Box(x0=0, y0=0, x1=1, y1=1).union(Box(x0=2, y0=-1, x1=3, y1=0.5)) == Box(x0=0, y0=-1, x1=3, y1=1)
    with pytest.raises(ValueError):
        Box.bounding(np.zeros((0, 2)))


def test_pixels_touched_are_clipped_and_relative_to_a_crop():
    box = Box(x0=2.5, y0=-3, x1=7.2, y1=4.0)
    assert box.pixel_bounds(6, 10) == (2, 0, 6, 4)
    mask = np.zeros((10, 6), np.uint8)
    mask[box.pixel_slices((0, 0, 6, 10))] = 1
    assert mask.sum() == 4 * 4 and mask[0, 2] == 1 and mask[3, 5] == 1 and mask[4, 2] == 0
    rows, cols = box.pixel_slices((4, 1, 9, 9))  # a crop at x 4..8, y 1..8
    assert (rows, cols) == (slice(0, 3), slice(0, 4))
    assert box.pixel_slices((20, 20, 30, 30)) == (slice(0, 0), slice(0, 0))  # the box is not in that crop
