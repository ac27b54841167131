"""`cameras.json` (schema sitcoms3d.cameras/v1): one calibrated camera per frame, OpenCV axes.

A frame's camera is a pinhole (`intrinsics`) with an optional OpenCV lens distortion (`distortion`: k1, k2, p1,
p2, k3 in OpenCV's `distCoeffs` order; absent or all zero = pinhole). Consumers that work on pinhole pixels
undistort to the pinhole camera of the same `intrinsics` (keypoints before fitting, frames for the NeRF).

Pixel coordinates follow COLMAP: pixel (u, v) covers [u, u+1) x [v, v+1), so its centre is (u + 0.5, v + 0.5)
and a principal point of (width/2, height/2) is the image centre."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, Field, field_validator, model_validator

from shared.stage_contract import StrictModel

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


DISTORTION_COEFFICIENTS = ("k1", "k2", "p1", "p2", "k3")


class LensDistortion(StrictModel):
    """OpenCV's radial-tangential model (`cv2.undistortPoints`' distCoeffs k1, k2, p1, p2, k3) on normalised
    image coordinates. Also accepted as OpenCV's list [k1, k2, p1, p2] or [k1, k2, p1, p2, k3]."""

    model: Literal["opencv"] = "opencv"
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @model_validator(mode="before")
    @classmethod
    def _from_list(cls, value):
        if isinstance(value, (list, tuple)):
            if len(value) not in (4, 5):
                raise ValueError(f"distortion as a list is OpenCV's [k1, k2, p1, p2] or [k1, k2, p1, p2, k3], "
                                 f"got {len(value)} values")
            return dict(zip(DISTORTION_COEFFICIENTS, value))
        return value

    @field_validator(*DISTORTION_COEFFICIENTS)
    @classmethod
    def _finite(cls, v: float) -> float:
        if not np.isfinite(v):
            raise ValueError("distortion coefficients must be finite")
        return v

    def coefficients(self) -> np.ndarray:
        """[k1, k2, p1, p2, k3]: OpenCV's distCoeffs."""
        return np.array([getattr(self, k) for k in DISTORTION_COEFFICIENTS], dtype=float)

    def is_zero(self) -> bool:
        return not np.any(self.coefficients())


def radial_fold_radius(dist: LensDistortion, max_radius: float, samples: int = 256) -> float | None:
    """The first normalised radius up to `max_radius` where the radial distortion r(1 + k1 r² + k2 r⁴ + k3 r⁶)
    stops increasing (the lens model folds the image over there, so it cannot be undone), else None."""
    r = np.linspace(0.0, max_radius, samples)
    derivative = 1 + 3 * dist.k1 * r**2 + 5 * dist.k2 * r**4 + 7 * dist.k3 * r**6
    bad = np.nonzero(derivative <= 0)[0]
    return float(r[bad[0]]) if len(bad) else None


class CameraFrame(BaseModel):
    """One frame's camera. `camtoworld` maps camera coordinates (x right, y down, z forward) to world."""

    image_name: str
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: Matrix | None = None
    camtoworld: Matrix | None = None
    distortion: LensDistortion | None = None  # None or all zero: pinhole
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

    @model_validator(mode="after")
    def _distortion_invertible(self) -> "CameraFrame":
        if self.distortion is None or self.intrinsics is None or self.distortion.is_zero():
            return self
        K = np.asarray(self.intrinsics, dtype=float)
        corners = np.array([[0, 0], [self.width, 0], [0, self.height], [self.width, self.height]], dtype=float)
        radius = float(np.max(np.hypot((corners[:, 0] - K[0, 2]) / K[0, 0], (corners[:, 1] - K[1, 2]) / K[1, 1])))
        fold = radial_fold_radius(self.distortion, radius)
        if fold is not None:
            raise ValueError(f"distortion of {self.image_name} folds the image over at normalised radius {fold:.3f} "
                             f"(the image corners reach {radius:.3f}): it cannot be undone")
        return self

    def dist_coeffs(self) -> np.ndarray | None:
        """OpenCV distCoeffs [k1, k2, p1, p2, k3], None for a pinhole camera."""
        if self.distortion is None or self.distortion.is_zero():
            return None
        return self.distortion.coefficients()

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
