"""Pinhole camera helpers, OpenCV convention: x_cam = R x_world + t, x right, y down, z forward."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

from shared.contracts.cameras import CameraFrame
from shared.geometry.distortion import undistort_points  # noqa: F401  (the benchmarks' import path)
from shared.errors import InputError


@dataclasses.dataclass(frozen=True)
class Camera:
    """Intrinsics K [3,3], world->camera rotation R [3,3] and translation t [3] (metres), image size."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int
    name: str = ""

    @staticmethod
    def from_frame(frame: CameraFrame) -> "Camera":
        if frame.intrinsics is None:
            raise InputError(f"camera of {frame.image_name} has no intrinsics")
        if frame.camtoworld is None:
            raise InputError(f"camera of {frame.image_name} is not registered (no camtoworld)")
        w2c = frame.w2c()
        return Camera(frame.K(), w2c[:3, :3].copy(), w2c[:3, 3].copy(), frame.width, frame.height, frame.image_name)

    @staticmethod
    def intrinsics_only(K: np.ndarray, width: int, height: int, name: str = "") -> "Camera":
        """A camera whose frame is the world (R = I, t = 0): for fits without extrinsics."""
        return Camera(np.asarray(K, float), np.eye(3), np.zeros(3), width, height, name)

    @staticmethod
    def heuristic(width: int, height: int, focal_factor: float = 1.0, name: str = "") -> "Camera":
        """No calibration: focal = focal_factor * max(width, height), principal point at the centre."""
        return Camera.intrinsics_only(heuristic_K(width, height, focal_factor), width, height, name)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        return -self.R.T @ self.t

    @property
    def P(self) -> np.ndarray:
        """3x4 projection matrix K [R | t]."""
        return self.K @ np.hstack([self.R, self.t[:, None]])

    def to_camera(self, points_world: np.ndarray) -> np.ndarray:
        return points_world @ self.R.T + self.t

    def to_world(self, points_cam: np.ndarray) -> np.ndarray:
        return (points_cam - self.t) @ self.R

    def project(self, points_world: np.ndarray) -> np.ndarray:
        """[...,3] world points -> [...,2] pixels (points behind the camera give meaningless pixels)."""
        pc = self.to_camera(np.asarray(points_world, float))
        uv = pc @ self.K.T
        return uv[..., :2] / np.maximum(uv[..., 2:3], 1e-9)

    def with_world(self, R: np.ndarray, t: np.ndarray) -> "Camera":
        return dataclasses.replace(self, R=np.asarray(R, float), t=np.asarray(t, float))


FocalSource = Literal["cameras", "shot", "default_fov"]


@dataclasses.dataclass(frozen=True)
class FrameView:
    """The camera a frame's people are fitted in. Calibrated: its registered camera (world = cameras.json's).
    Uncalibrated (no registered camera): intrinsics only, the world is the frame's own camera, and the focal is
    the frame's own intrinsics ("cameras"), its shot's registered frames' median ("shot"), or the default
    field of view ("default_fov": focal_factor * max(width, height))."""

    camera: Camera
    calibrated: bool
    focal_source: FocalSource

    @property
    def focal_px(self) -> float:
        return float(self.camera.K[0, 0])


def shot_focal_factors(frames: Sequence[CameraFrame]) -> dict[str | None, float]:
    """Per shot: the median of focal / max(width, height) over its registered frames."""
    by_shot: dict[str | None, list[float]] = {}
    for f in frames:
        if f.registered and f.camtoworld is not None and f.intrinsics is not None:
            by_shot.setdefault(f.shot, []).append(float(f.K()[0, 0]) / max(f.width, f.height))
    return {shot: float(np.median(v)) for shot, v in by_shot.items()}


def frame_views(frames: Sequence[CameraFrame], default_focal_factor: float) -> list[FrameView]:
    """The camera of every frame: registered ones as they are, the others uncalibrated (FrameView)."""
    factors = shot_focal_factors(frames)
    out = []
    for f in frames:
        if f.registered and f.camtoworld is not None:
            out.append(FrameView(Camera.from_frame(f), True, "cameras"))
        elif f.intrinsics is not None:
            out.append(FrameView(Camera.intrinsics_only(f.K(), f.width, f.height, f.image_name), False, "cameras"))
        elif f.shot in factors:
            out.append(FrameView(Camera.heuristic(f.width, f.height, factors[f.shot], f.image_name), False, "shot"))
        else:
            out.append(FrameView(Camera.heuristic(f.width, f.height, default_focal_factor, f.image_name), False,
                                 "default_fov"))
    return out


def heuristic_K(width: int, height: int, focal_factor: float = 1.0) -> np.ndarray:
    f = focal_factor * float(max(width, height))
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def relative_pose(a: Camera, b: Camera) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) mapping camera-a coordinates to camera-b coordinates."""
    R = b.R @ a.R.T
    return R, b.t - R @ a.t


def project_torch(points: torch.Tensor, K: torch.Tensor, R: torch.Tensor, t: torch.Tensor, min_depth: float = 1e-3) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched projection: points [B,N,3], K/R [B,3,3], t [B,3] -> (pixels [B,N,2], depth [B,N])."""
    pc = points @ R.transpose(1, 2) + t[:, None]
    depth = pc[..., 2]
    z = depth.clamp(min=min_depth)
    uv = pc[..., :2] / z[..., None]
    pix = uv @ K[:, :2, :2].transpose(1, 2) + K[:, None, :2, 2]
    return pix, depth


def triangulate_dlt(
    projections: np.ndarray, points: np.ndarray, weights: np.ndarray | None = None, normalise_rows: bool = True
) -> np.ndarray:
    """Weighted DLT triangulation, batched.

    projections [..., V, 3, 4], points [..., V, 2], weights [..., V] (0 drops a view) -> [..., 3].
    Rows where fewer than two views have weight get NaN. `normalise_rows=False` keeps the textbook
    rows (x P3 - P1) unscaled, as Pose2Sim writes them: only to reproduce its triangulation.
    """
    P = np.asarray(projections, float)
    x = np.asarray(points, float)
    w = np.ones(x.shape[:-1]) if weights is None else np.asarray(weights, float)
    rows_a = x[..., 0:1] * P[..., 2, :] - P[..., 0, :]
    rows_b = x[..., 1:2] * P[..., 2, :] - P[..., 1, :]
    A = np.stack([rows_a, rows_b], axis=-2)  # [...,V,2,4]
    if normalise_rows:  # views then weigh by `w`, not by their pixel scale
        A = A / np.maximum(np.linalg.norm(A, axis=-1, keepdims=True), 1e-12)
    A = A * w[..., None, None]
    A = A.reshape(*A.shape[:-3], -1, 4)
    _, _, vt = np.linalg.svd(A)
    X = vt[..., -1, :]
    out = X[..., :3] / np.where(np.abs(X[..., 3:4]) < 1e-12, np.nan, X[..., 3:4])
    enough = (w > 0).sum(-1) >= 2
    out[~enough] = np.nan
    return out
