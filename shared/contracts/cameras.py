"""`cameras.json` (schema sitcoms3d.cameras/v1): one calibrated pinhole camera per frame, OpenCV axes.

Pixel coordinates follow COLMAP: pixel (u, v) covers [u, u+1) x [v, v+1), so its centre is (u + 0.5, v + 0.5)
and a principal point of (width/2, height/2) is the image centre."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, Field, field_validator

CAMERAS_SCHEMA = "sitcoms3d.cameras/v1"

Matrix = list[list[float]]


def check_matrix(value: Matrix | None, rows: int, cols: int, name: str) -> Matrix | None:
    if value is None:
        return None
    arr = np.asarray(value, dtype=float)
    if arr.shape != (rows, cols):
        raise ValueError(f"{name} must be {rows}x{cols}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    return arr.tolist()


class CameraFrame(BaseModel):
    """One frame's camera. `camtoworld` maps camera coordinates (x right, y down, z forward) to world."""

    image_name: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: Matrix | None = None
    camtoworld: Matrix | None = None
    registered: bool = False
    shot: str | None = None
    time_s: float | None = None
    reprojection_error_px: float | None = None

    @field_validator("intrinsics")
    @classmethod
    def _intrinsics_3x3(cls, v: Matrix | None) -> Matrix | None:
        return check_matrix(v, 3, 3, "intrinsics")

    @field_validator("camtoworld")
    @classmethod
    def _camtoworld_4x4(cls, v: Matrix | None) -> Matrix | None:
        return check_matrix(v, 4, 4, "camtoworld")

    def K(self) -> np.ndarray:
        if self.intrinsics is None:
            raise ValueError(f"frame {self.image_name} has no intrinsics")
        return np.asarray(self.intrinsics, dtype=float)

    def c2w(self) -> np.ndarray:
        if self.camtoworld is None:
            raise ValueError(f"frame {self.image_name} is not registered")
        return np.asarray(self.camtoworld, dtype=float)

    def w2c(self) -> np.ndarray:
        return np.linalg.inv(self.c2w())


class CamerasFile(BaseModel):
    schema_: Literal["sitcoms3d.cameras/v1"] = Field(CAMERAS_SCHEMA, alias="schema")
    convention: Literal["opencv"] = "opencv"
    frames: list[CameraFrame]

    model_config = {"populate_by_name": True}

    def registered(self) -> list[CameraFrame]:
        return [f for f in self.frames if f.registered and f.camtoworld is not None]

    def by_name(self) -> dict[str, CameraFrame]:
        return {f.image_name: f for f in self.frames}

    def to_json(self) -> str:
        return self.model_dump_json(by_alias=True, indent=1)
