"""Ray-box intersection in model space. The box itself (`SceneBox`, stored as nerf/scene_box.json) and how it is
derived from the sparse points (`SceneBoxConfig`) live in shared.contracts.scene."""

from __future__ import annotations

import torch

from shared.contracts.scene import SceneBox, SceneBoxConfig

__all__ = ["SceneBox", "SceneBoxConfig", "ray_aabb"]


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
