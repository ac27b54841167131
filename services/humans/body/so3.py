"""Rotation helpers shared by the body models and the fitter: axis-angle <-> matrix, cross-product matrices."""

from __future__ import annotations

import torch


def homogeneous(rot: torch.Tensor, trans: torch.Tensor) -> torch.Tensor:
    bottom = torch.zeros(*rot.shape[:-2], 1, 4, dtype=rot.dtype)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([rot, trans[..., None]], -1), bottom], -2)


def skew(v: torch.Tensor) -> torch.Tensor:
    """[...,3] -> [...,3,3] cross-product matrices."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*v.shape, 3)



def rotvec_to_rotmat(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues with a series expansion near 0, safe for autograd at exactly zero."""
    theta2 = (rotvec * rotvec).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-8
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], -1).reshape(*rotvec.shape[:-1], 3, 3)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand_as(k)
    return eye + a * k + b * (k @ k)



def rotmat_to_rotvec(rotmat: torch.Tensor) -> torch.Tensor:
    import roma

    return roma.rotmat_to_rotvec(rotmat)


def left_jacobian_inv(phi: torch.Tensor) -> torch.Tensor:
    """Inverse left Jacobian of SO(3) at axis-angle phi [...,3] -> [...,3,3]."""
    theta = phi.norm(dim=-1, keepdim=True)[..., None].clamp(min=1e-8)
    k = skew(phi)
    small = theta < 1e-3
    half = theta / 2
    coef = torch.where(small, torch.full_like(theta, 1.0 / 12.0), (1 - half * torch.cos(half) / torch.sin(half).clamp(min=1e-12)) / theta**2)
    eye = torch.eye(3, dtype=phi.dtype).expand_as(k)
    return eye - 0.5 * k + coef * (k @ k)
