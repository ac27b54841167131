"""Anthropometric priors and robust penalties, the one place the fitter's robust kernel and hinge limits are
defined. Every energy returns one value per body, [B]; `gmof_irls_weight` and `joint_limit_rows` are the
same penalties in the form the least-squares solver takes (terms.py)."""

from __future__ import annotations

import math

import torch

from services.humans.body.interface import Hinge
from services.humans.fit.config import PriorConfig


def gmof(squared: torch.Tensor, sigma: float) -> torch.Tensor:
    """Geman-McClure on a squared residual: sigma^2 x^2 / (sigma^2 + x^2); ~x^2 near 0, saturates at sigma^2."""
    s2 = sigma * sigma
    return s2 * squared / (s2 + squared)


def gmof_irls_weight(squared: torch.Tensor, sigma: float) -> torch.Tensor:
    """d gmof / d squared = sigma^4 / (sigma^2 + x^2)^2: the IRLS weight that turns `gmof` into a
    weighted sum of squares at the current residuals."""
    s2 = sigma * sigma
    return s2 * s2 / (s2 + squared) ** 2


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


def joint_limit_rows(phi: torch.Tensor, d_phi: torch.Tensor, hinges: tuple[Hinge, ...], weight: float,
                     off_axis_weight: float = 1.0) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """`weight * joint_limits` as least-squares rows: per hinge the residuals (negative flexion, flexion
    past the limit, off-axis rotation) and their Jacobians, from pose axis-angles phi [C,np,P,3] and
    d phi / d parameters [C,np,P,3,n_par]."""
    C, n_par, dtype = phi.shape[0], d_phi.shape[-1], phi.dtype
    sl = math.sqrt(weight)
    so = math.sqrt(weight * off_axis_weight)
    rows = []
    for h in hinges:
        a = torch.tensor(h.axis, dtype=dtype)
        ph = phi[:, :, h.pose_index]  # [C,np,3]
        blk = d_phi[:, :, h.pose_index]  # [C,np,3,n_par]
        theta = ph @ a
        dtheta = torch.einsum("d,cpdn->cpn", a, blk)
        under, over = (theta < 0).to(dtype), (theta > h.max_angle).to(dtype)
        rows.append((sl * torch.relu(-theta), -sl * under[..., None] * dtheta))
        rows.append((sl * torch.relu(theta - h.max_angle), sl * over[..., None] * dtheta))
        proj = torch.eye(3, dtype=dtype) - torch.outer(a, a)
        rows.append(((so * ph @ proj.T).reshape(C, -1), (so * torch.einsum("de,cpen->cpdn", proj, blk)).reshape(C, -1, n_par)))
    return rows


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
