"""Anthropometric priors and robust penalties. Every energy returns one value per body, [B]."""

from __future__ import annotations

import torch
from pydantic import BaseModel, Field

from services.humans.body_model import Hinge


class PriorConfig(BaseModel):
    height_mean_m: float = 1.72  # 1.5-1.95 m is mean +- 2 std
    height_std_m: float = Field(0.1125, gt=0.0)
    hinge_off_axis_weight: float = 1.0  # a hinge rotating about another axis (knee twist/side bend)


def gmof(squared: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure on a squared residual: sigma^2 x^2 / (sigma^2 + x^2); ~x^2 near 0, saturates at sigma^2."""
    s2 = sigma * sigma
    return s2 * squared / (s2 + squared)


def geman_mcclure(x: torch.Tensor, rho: float) -> torch.Tensor:
    """Normalised Geman-McClure of a non-negative quantity: x^2 / (x^2 + rho^2), in [0, 1)."""
    x2 = x * x
    return x2 / (x2 + rho * rho)


def pose_l2(pose: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """L2 on the axis-angle of the posed body bones: pose [B,P,3] -> [B]."""
    sq = (pose * pose).sum(-1)
    if weights is not None:
        sq = sq * weights
    return sq.sum(-1)


def joint_limits(pose: torch.Tensor, hinges: tuple[Hinge, ...], off_axis_weight: float = 1.0) -> torch.Tensor:
    """Knees and elbows bend one way: penalise negative flexion, flexion past `max_angle`, and
    rotation about any other axis. pose [B,P,3] -> [B]."""
    if not hinges:
        return pose.new_zeros(pose.shape[0])
    idx = torch.tensor([h.pose_index for h in hinges])
    axes = torch.tensor([h.axis for h in hinges], dtype=pose.dtype)
    limits = torch.tensor([h.max_angle for h in hinges], dtype=pose.dtype)
    rot = pose[:, idx]  # [B,H,3]
    flex = (rot * axes).sum(-1)
    off = rot - flex[..., None] * axes
    bad = torch.relu(-flex) ** 2 + torch.relu(flex - limits) ** 2
    return (bad + off_axis_weight * (off * off).sum(-1)).sum(-1)


def height_prior(height: torch.Tensor, config: PriorConfig) -> torch.Tensor:
    """Gaussian negative log-likelihood (up to a constant) of the standing height, metres."""
    return ((height - config.height_mean_m) / config.height_std_m) ** 2


def shape_outside(shape: torch.Tensor, shape_range: tuple[float, float]) -> torch.Tensor:
    """[..., S] how far each shape parameter lies outside the model's range (0 inside)."""
    return shape - shape.clamp(*shape_range)


def shape_bounds(shape: torch.Tensor, shape_range: tuple[float, float]) -> torch.Tensor:
    """[B] squared distance of the shape parameters [B,S] outside the model's range."""
    return (shape_outside(shape, shape_range) ** 2).sum(-1)


def shape_l2(shape: torch.Tensor, average: torch.Tensor, height_index: int | None) -> torch.Tensor:
    """Weak pull of the non-height shape parameters towards the model's average body (height has its own prior)."""
    d = shape - average
    if height_index is not None:
        d = torch.cat([d[:, :height_index], d[:, height_index + 1 :]], 1)
    return (d * d).sum(-1)
