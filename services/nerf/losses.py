"""NeRF-W loss and image metrics."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from services.nerf.config import LossConfig
from services.nerf.renderer import RenderOutput, SampleWeights, distortion_loss, sum_per_ray


@dataclass
class LossTerms:
    total: torch.Tensor
    color: torch.Tensor
    beta: torch.Tensor
    transient: torch.Tensor
    coarse: torch.Tensor
    distortion: torch.Tensor
    mse_static: float  # for PSNR logging (no grad)


def nerfw_loss(out: RenderOutput, target: torch.Tensor, config: LossConfig | None = None) -> LossTerms:
    """‖C − Ĉ‖² / (2β²) + log β (+ offset) + λ_u · mean σ^τ; plain MSE without a transient field."""
    cfg = config or LossConfig()
    zero = out.rgb.new_zeros(())
    if out.beta is None:
        color = (out.rgb - target).square().mean()
        beta_term, transient_term = zero, zero
    else:
        beta = out.beta[:, None]
        color = ((out.rgb - target).square() / (2.0 * beta.square())).mean()
        beta_term = cfg.beta_log_offset + torch.log(out.beta).mean()
        sig = out.transient_sigma
        transient_term = cfg.lambda_u * sig.mean() if sig is not None and sig.numel() > 0 else zero
    coarse = out.extras.get("rgb_coarse")
    coarse_term = (coarse - target).square().mean() * cfg.coarse_weight if coarse is not None else zero
    dist_term = zero
    if cfg.distortion_weight > 0 and out.samples is not None:
        dist_term = cfg.distortion_weight * distortion_loss(out.samples)
    total = color + beta_term + transient_term + coarse_term + dist_term
    with torch.no_grad():
        mse_static = float((out.rgb_static - target).square().mean().item())
    return LossTerms(total, color, beta_term, transient_term, coarse_term, dist_term, mse_static)


def sparse_depth_loss(s: SampleWeights, depth: torch.Tensor, band: torch.Tensor, config: LossConfig) -> torch.Tensor:
    """Depth rays through SfM points (DS-NeRF's idea, with a band instead of its Gaussian): the static weight in
    front of depth - band (free space) and the light left past depth + band (the ray should end at the point),
    each a mean over the rays. `s` holds each ray's samples up to depth + band (`NerfModel.depth_weights`)."""
    r = s.ray_indices
    front = sum_per_ray(s.weights * (s.t_mid < depth[r] - band[r]), r, s.num_rays)
    reached = sum_per_ray(s.weights * (s.t_mid <= depth[r] + band[r]), r, s.num_rays)
    return (config.depth_free_space_weight * front.mean()
            + config.depth_surface_weight * (1.0 - reached).clamp_min(0.0).mean())


def mse_to_psnr(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-10))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """PSNR of images in [0, 1] (static-only render vs ground truth at evaluation)."""
    return mse_to_psnr(float((pred.clamp(0.0, 1.0) - target).square().mean().item()))
