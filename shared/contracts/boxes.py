"""Image-space boxes (pixels, x right, y down), shared by person detection and keypoints."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, Field, model_validator

from shared.errors import InputError


class Box(BaseModel):
    x0: float
    y0: float
    x1: float
    y1: float

    @model_validator(mode="after")
    def _ordered(self) -> "Box":
        vals = (self.x0, self.y0, self.x1, self.y1)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError("box has non-finite coordinates")
        if self.x1 < self.x0 or self.y1 < self.y0:
            raise ValueError(f"box corners out of order: {vals}")
        return self

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def height(self) -> float:
        return self.y1 - self.y0

    @property
    def area(self) -> float:
        return self.width * self.height

    @property
    def diagonal(self) -> float:
        return math.hypot(self.width, self.height)

    @property
    def centre(self) -> np.ndarray:
        return np.array([0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1)])

    def as_array(self) -> np.ndarray:
        return np.array([self.x0, self.y0, self.x1, self.y1])

    @staticmethod
    def bounding(points: np.ndarray) -> "Box":
        """The smallest box holding points [N, 2] (N >= 1)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if not len(pts):
            raise ValueError("no points to bound")
        (x0, y0), (x1, y1) = pts.min(0), pts.max(0)
        return Box(x0=x0, y0=y0, x1=x1, y1=y1)

    def grown(self, fraction: float, per_axis: bool = False) -> "Box":
        """Grown by `fraction` of its larger side on each side (`per_axis`: of its width in x, its height in y)."""
        dx = dy = fraction * max(self.width, self.height)
        if per_axis:
            dx, dy = fraction * self.width, fraction * self.height
        return Box(x0=self.x0 - dx, y0=self.y0 - dy, x1=self.x1 + dx, y1=self.y1 + dy)

    def union(self, other: "Box") -> "Box":
        return Box(x0=min(self.x0, other.x0), y0=min(self.y0, other.y0), x1=max(self.x1, other.x1),
                   y1=max(self.y1, other.y1))

    def clipped(self, width: float, height: float) -> "Box":
        """The part inside the image [0, width] x [0, height] (a box outside it: zero-area on its edge)."""
        x0, x1 = (min(max(v, 0.0), width) for v in (self.x0, self.x1))
        y0, y1 = (min(max(v, 0.0), height) for v in (self.y0, self.y1))
        return Box(x0=x0, y0=y0, x1=x1, y1=y1)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """[N] bool: which points [N, 2] lie in the box, edges included."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        return (xy[:, 0] >= self.x0) & (xy[:, 0] <= self.x1) & (xy[:, 1] >= self.y0) & (xy[:, 1] <= self.y1)

    def pixel_bounds(self, width: int, height: int) -> tuple[int, int, int, int]:
        """The pixels the box touches, (x0, y0, x1, y1) with x1/y1 exclusive, clipped to a width x height image."""
        x0, x1 = (int(min(max(v, 0), width)) for v in (math.floor(self.x0), math.ceil(self.x1)))
        y0, y1 = (int(min(max(v, 0), height)) for v in (math.floor(self.y0), math.ceil(self.y1)))
        return x0, y0, x1, y1

    def pixel_slices(self, window: tuple[int, int, int, int]) -> tuple[slice, slice]:
        """Rows and columns, of a crop at `window` (x0, y0, x1, y1 pixels, x1/y1 exclusive), the box touches."""
        x0, y0, x1, y1 = window
        bx0, by0, bx1, by1 = self.pixel_bounds(x1, y1)
        return slice(max(by0, y0) - y0, max(by1, y0) - y0), slice(max(bx0, x0) - x0, max(bx1, x0) - x0)

    def iou(self, other: "Box") -> float:
        w = min(self.x1, other.x1) - max(self.x0, other.x0)
        h = min(self.y1, other.y1) - max(self.y0, other.y0)
        inter = max(w, 0.0) * max(h, 0.0)
        union = self.area + other.area - inter
        return inter / union if union > 0 else 0.0

    @staticmethod
    def of(value: Any) -> "Box":
        """From a Box (or subclass), an object with x0..y1, or an (x0, y0, x1, y1) sequence."""
        if isinstance(value, Box):
            return value
        if all(hasattr(value, k) for k in ("x0", "y0", "x1", "y1")):
            return Box(x0=value.x0, y0=value.y0, x1=value.x1, y1=value.y1)
        seq = list(value)
        if len(seq) != 4:
            raise InputError(f"a box is (x0, y0, x1, y1), got {len(seq)} numbers")
        return Box(x0=seq[0], y0=seq[1], x1=seq[2], y1=seq[3])


class ScoredBox(Box):
    score: float = Field(ge=0.0, le=1.0)
