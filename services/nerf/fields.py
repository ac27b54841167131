"""NeRF-W fields on a hash grid: static density + appearance-conditioned colour, and a transient field."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from services.nerf.config import FieldConfig
from services.nerf.encodings import HashGridEncoding, SphericalHarmonics


class _TruncExp(torch.autograd.Function):
    """exp() whose gradient is clamped, so a large pre-activation cannot blow up a step (Instant-NGP)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(-15.0, 15.0))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)


def mlp(in_dim: int, hidden: int, layers: int, out_dim: int) -> nn.Sequential:
    """`layers` hidden ReLU layers of width `hidden`, linear output."""
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


class StaticField(nn.Module):
    """σ(x) from hash grid + tiny MLP; colour from geometry features, SH(view dir) and appearance."""

    def __init__(self, config: FieldConfig) -> None:
        super().__init__()
        self.config = config
        self.encoding = HashGridEncoding(config.hash_grid)
        self.density_net = mlp(
            self.encoding.output_dim, config.density_hidden, config.density_layers, 1 + config.geo_feat_dim
        )
        self.dir_encoding = SphericalHarmonics(config.sh_degree)
        self.color_net = mlp(
            config.geo_feat_dim + self.dir_encoding.output_dim + config.appearance_dim,
            config.color_hidden,
            config.color_layers,
            3,
        )

    def density(self, x_model: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Model-space points [S, 3] -> density [S] (per model unit) and geometry features [S, G]."""
        h = self.density_net(self.encoding((x_model + 1.0) * 0.5))
        sigma = trunc_exp(h[:, 0] + self.config.density_bias)
        return sigma, h[:, 1:]

    def color(self, geo_feat: torch.Tensor, dirs: torch.Tensor, appearance: torch.Tensor | None) -> torch.Tensor:
        parts = [geo_feat, self.dir_encoding(dirs)]
        if self.config.appearance_dim > 0:
            if appearance is None:
                appearance = geo_feat.new_zeros(geo_feat.shape[0], self.config.appearance_dim)
            parts.append(appearance)
        return torch.sigmoid(self.color_net(torch.cat(parts, dim=-1)))


class TransientField(nn.Module):
    """NeRF-W transient head: (geometry features, per-image transient code) -> σ_τ, c_τ, β."""

    def __init__(self, config: FieldConfig) -> None:
        super().__init__()
        self.config = config
        self.net = mlp(config.geo_feat_dim + config.transient_dim, config.transient_hidden, config.transient_layers, 5)

    def forward(
        self, geo_feat: torch.Tensor, transient_code: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        h = self.net(torch.cat([geo_feat, transient_code], dim=-1))
        sigma = F.softplus(h[:, 0] - 2.0)  # starts nearly empty: the static field explains the image first
        rgb = torch.sigmoid(h[:, 1:4])
        beta = F.softplus(h[:, 4])
        return sigma, rgb, beta


class NerfWField(nn.Module):
    """Static + transient fields and the per-image appearance / transient embeddings."""

    def __init__(self, config: FieldConfig, num_images: int) -> None:
        super().__init__()
        self.config = config
        self.num_images = num_images
        self.static = StaticField(config)
        self.appearance = nn.Embedding(num_images, max(config.appearance_dim, 1))
        nn.init.normal_(self.appearance.weight, std=0.01)
        self.transient = TransientField(config) if config.use_transient else None
        self.transient_codes = nn.Embedding(num_images, config.transient_dim) if config.use_transient else None
        if self.transient_codes is not None:
            nn.init.normal_(self.transient_codes.weight, std=0.01)

    def appearance_of(self, image_idx: torch.Tensor) -> torch.Tensor | None:
        return self.appearance(image_idx) if self.config.appearance_dim > 0 else None

    def mean_appearance(self) -> torch.Tensor:
        return self.appearance.weight.detach().mean(dim=0)
