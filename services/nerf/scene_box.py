"""Robust scene normalisation: a world-space box from sparse SfM points, and world <-> model transforms."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field, model_validator

from shared.errors import InputError

Vec3 = tuple[float, float, float]


class SceneBoxConfig(BaseModel):
    percentile_low: float = Field(2.0, ge=0.0, le=50.0)
    percentile_high: float = Field(98.0, ge=50.0, le=100.0)
    margin: float = Field(0.1, ge=0.0)  # fraction of each side added on both ends
    include_cameras: bool = False  # grow the box to hold every camera centre too
    min_side: float = Field(1e-3, gt=0.0)  # degenerate point sets still get a usable box


class SceneBox(BaseModel):
    """Axis-aligned world box; model coordinates are `(world - center) / scale`, inside [-1, 1]^3."""

    aabb_min: Vec3
    aabb_max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "SceneBox":
        if not all(lo < hi for lo, hi in zip(self.aabb_min, self.aabb_max)):
            raise InputError(f"scene box min {self.aabb_min} must be below max {self.aabb_max} on every axis")
        return self

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.aabb_min) + np.asarray(self.aabb_max)) / 2.0

    @property
    def scale(self) -> float:
        """World units per model unit: the longest half-side."""
        return float(np.max(np.asarray(self.aabb_max) - np.asarray(self.aabb_min)) / 2.0)

    def world_to_model_matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] /= self.scale
        m[:3, 3] = -self.center / self.scale
        return m

    def model_to_world_matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = self.center
        return m

    def world_to_model(self, points: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        if isinstance(points, torch.Tensor):
            c = torch.as_tensor(self.center, dtype=points.dtype, device=points.device)
            return (points - c) / self.scale
        return (np.asarray(points, dtype=float) - self.center) / self.scale

    def model_to_world(self, points: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
        if isinstance(points, torch.Tensor):
            c = torch.as_tensor(self.center, dtype=points.dtype, device=points.device)
            return points * self.scale + c
        return np.asarray(points, dtype=float) * self.scale + self.center

    def model_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """The box in model space (a sub-box of [-1, 1]^3 touching it on the longest axis)."""
        lo = self.world_to_model(np.asarray(self.aabb_min))
        hi = self.world_to_model(np.asarray(self.aabb_max))
        return np.asarray(lo), np.asarray(hi)

    def save(self, path: Path) -> None:
        Path(path).write_text(self.to_json())

    def to_json(self) -> str:
        doc = self.model_dump()
        doc["center"] = self.center.tolist()
        doc["scale"] = self.scale
        doc["world_to_model"] = self.world_to_model_matrix().tolist()
        return json.dumps(doc, indent=1)

    @classmethod
    def load(cls, path: Path) -> "SceneBox":
        doc = json.loads(Path(path).read_text())
        return cls(aabb_min=tuple(doc["aabb_min"]), aabb_max=tuple(doc["aabb_max"]))

    @classmethod
    def from_points(
        cls,
        points: np.ndarray | None,
        camera_centers: np.ndarray | None = None,
        config: SceneBoxConfig | None = None,
    ) -> "SceneBox":
        """Percentile box of the sparse points (outliers dropped), grown by a margin."""
        cfg = config or SceneBoxConfig()
        pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        cams = np.zeros((0, 3)) if camera_centers is None else np.asarray(camera_centers, dtype=float).reshape(-1, 3)
        if len(pts) == 0 and len(cams) == 0:
            raise InputError("scene box needs sparse points or camera centres")
        if len(pts) > 0:
            lo = np.percentile(pts, cfg.percentile_low, axis=0)
            hi = np.percentile(pts, cfg.percentile_high, axis=0)
        else:
            lo, hi = cams.min(axis=0), cams.max(axis=0)
        if cfg.include_cameras and len(cams) > 0:
            lo, hi = np.minimum(lo, cams.min(axis=0)), np.maximum(hi, cams.max(axis=0))
        side = np.maximum(hi - lo, cfg.min_side)
        mid = (lo + hi) / 2.0
        lo, hi = mid - side * (0.5 + cfg.margin), mid + side * (0.5 + cfg.margin)
        return cls(aabb_min=tuple(float(v) for v in lo), aabb_max=tuple(float(v) for v in hi))


def ray_aabb(
    origins: torch.Tensor,
    dirs: torch.Tensor,
    aabb_min: torch.Tensor,
    aabb_max: torch.Tensor,
    near_min: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab test. Returns near, far ([R]) and a hit mask; near is clamped to `near_min` (cameras inside)."""
    safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    inv = 1.0 / safe
    t0 = (aabb_min - origins) * inv
    t1 = (aabb_max - origins) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(near_min)
    far = torch.maximum(t0, t1).amin(dim=-1)
    hit = far > near
    far = torch.where(hit, far, near)
    return near, far, hit
