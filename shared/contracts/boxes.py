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

    def as_array(self) -> np.ndarray:
        return np.array([self.x0, self.y0, self.x1, self.y1])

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
