"""Plain NeRF-W baseline: positional-encoding MLPs with stratified coarse + hierarchical fine sampling.

Same interface as the hash model (`NerfModel`), trained by the same trainer, losses and time budget,
so a benchmark can run both side by side.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from services.nerf.config import BaselineModelConfig
from services.nerf.data import RayBundle
from services.nerf.encodings import FourierEncoding
from services.nerf.models import NerfModel
from services.nerf.renderer import RenderOutput, StaticSamples, composite, composite_static, transmittance
from shared.contracts.scene import SceneBox


class NerfMLP(nn.Module):
    """NeRF trunk (with one skip) -> σ and features; colour head conditioned on direction (+ appearance)."""

    def __init__(self, config: BaselineModelConfig, with_appearance: bool, with_transient: bool) -> None:
        super().__init__()
        self.config = config
        self.pos_enc = FourierEncoding(config.pos_frequencies)
        self.dir_enc = FourierEncoding(config.dir_frequencies)
        d_in = self.pos_enc.output_dim(3)
        w = config.width
        self.trunk = nn.ModuleList()
        for i in range(config.depth):
            d = d_in if i == 0 else w + (d_in if i == config.skip_layer else 0)
            self.trunk.append(nn.Linear(d, w))
        self.sigma_head = nn.Linear(w, 1)
        self.feature = nn.Linear(w, w)
        self.app_dim = config.appearance_dim if with_appearance else 0
        self.color_head = nn.Sequential(
            nn.Linear(w + self.dir_enc.output_dim(3) + self.app_dim, w // 2), nn.ReLU(inplace=True), nn.Linear(w // 2, 3)
        )
        self.transient: nn.Sequential | None = None
        if with_transient:
            layers: list[nn.Module] = []
            d = w + config.transient_dim
            for _ in range(config.transient_layers):
                layers += [nn.Linear(d, w // 2), nn.ReLU(inplace=True)]
                d = w // 2
            layers.append(nn.Linear(d, 5))
            self.transient = nn.Sequential(*layers)

    def trunk_features(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        e = self.pos_enc(x)
        h = e
        for i, layer in enumerate(self.trunk):
            if i == self.config.skip_layer:
                h = torch.cat([h, e], dim=-1)
            h = F.relu(layer(h))
        return F.softplus(self.sigma_head(h)[:, 0] - 1.0), h

    def color(self, h: torch.Tensor, dirs: torch.Tensor, appearance: torch.Tensor | None) -> torch.Tensor:
        parts = [self.feature(h), self.dir_enc(dirs)]
        if self.app_dim > 0:
            parts.append(appearance if appearance is not None else h.new_zeros(h.shape[0], self.app_dim))
        return torch.sigmoid(self.color_head(torch.cat(parts, dim=-1)))

    def transient_outputs(self, h: torch.Tensor, code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        assert self.transient is not None
        out = self.transient(torch.cat([h, code], dim=-1))
        return F.softplus(out[:, 0] - 2.0), torch.sigmoid(out[:, 1:4]), F.softplus(out[:, 4])


def stratified_t(
    near: torch.Tensor, far: torch.Tensor, n: int, perturb: bool, generator: torch.Generator | None
) -> torch.Tensor:
    if perturb:
        u = torch.rand(near.shape[0], n, generator=generator).to(near.device)
    else:
        u = torch.full((near.shape[0], n), 0.5, device=near.device)
    steps = (torch.arange(n, device=near.device, dtype=near.dtype)[None] + u) / n
    return near[:, None] + (far - near)[:, None] * steps


def sample_pdf(
    bins: torch.Tensor, weights: torch.Tensor, n: int, perturb: bool, generator: torch.Generator | None
) -> torch.Tensor:
    """Inverse-CDF samples ([R, n]) from piecewise-constant weights [R, B] over bin edges [R, B+1]."""
    w = weights + 1e-5
    pdf = w / w.sum(dim=-1, keepdim=True)
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, dim=-1)], dim=-1)
    if perturb:
        u = torch.rand(cdf.shape[0], n, generator=generator).to(cdf.device)
    else:
        u = torch.linspace(0.0, 1.0, n, device=cdf.device).expand(cdf.shape[0], n)
    u = u.contiguous()
    idx = torch.searchsorted(cdf, u, right=True)
    below = (idx - 1).clamp(0, cdf.shape[-1] - 1)
    above = idx.clamp(0, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, below), cdf.gather(-1, above)
    b0, b1 = bins.gather(-1, below), bins.gather(-1, above)
    denom = torch.where(c1 - c0 < 1e-5, torch.ones_like(c0), c1 - c0)
    return b0 + (u - c0) / denom * (b1 - b0)


def _deltas(t: torch.Tensor, far: torch.Tensor) -> torch.Tensor:
    d = t[:, 1:] - t[:, :-1]
    last = (far[:, None] - t[:, -1:]).clamp_min(1e-4)
    return torch.cat([d, last], dim=-1)


class NerfWBaseline(NerfModel):
    def __init__(self, config: BaselineModelConfig, num_images: int, scene_box: SceneBox) -> None:
        super().__init__()
        self.config = config
        self.scene_box = scene_box
        self.train_background = config.train_background
        self.eval_background = config.eval_background
        self.coarse = NerfMLP(config, with_appearance=False, with_transient=False)
        self.fine = NerfMLP(config, with_appearance=config.appearance_dim > 0, with_transient=config.use_transient)
        self.appearance = nn.Embedding(num_images, max(config.appearance_dim, 1))
        nn.init.normal_(self.appearance.weight, std=0.01)
        self.transient_codes = nn.Embedding(num_images, config.transient_dim) if config.use_transient else None
        if self.transient_codes is not None:
            nn.init.normal_(self.transient_codes.weight, std=0.01)
        self.register_buffer("train_step", torch.zeros((), dtype=torch.int64))

    def on_train_step(self, step: int, generator: torch.Generator | None = None) -> None:
        self.train_step.fill_(step)

    def appearance_embedding(self) -> nn.Embedding | None:
        return self.appearance if self.config.appearance_dim > 0 else None

    def static_density(self, x_model: torch.Tensor) -> torch.Tensor:
        return self.fine.trunk_features(x_model)[0]

    def param_groups(self, lr: float) -> list[dict]:
        return [{"params": list(self.parameters()), "lr": lr, "weight_decay": 0.0, "name": "all"}]

    def forward(  # type: ignore[override]
        self,
        rays: RayBundle,
        *,
        perturb: bool = False,
        background: torch.Tensor | None = None,
        appearance: torch.Tensor | None = None,
        with_transient: bool = True,
        generator: torch.Generator | None = None,
    ) -> RenderOutput:
        n_rays = len(rays)
        device = rays.origins.device
        if background is None:
            background = self.default_background(n_rays, device, perturb, generator)
        near, far = self.near_far(rays, self.config.near_min)
        t_all, coarse = self._depths(rays, near, far, background, perturb, generator)
        use_transient = (
            with_transient
            and appearance is None
            and self.config.use_transient
            and int(self.train_step) >= self.config.transient_start_step
        )
        fine = self._render(self.fine, rays, t_all, far, background, appearance, use_transient)
        fine.extras = {"rgb_coarse": coarse.rgb}
        return fine

    def _depths(self, rays: RayBundle, near: torch.Tensor, far: torch.Tensor, background: torch.Tensor,
                perturb: bool, generator: torch.Generator | None) -> tuple[torch.Tensor, RenderOutput]:
        """Sample depths [R, coarse + fine] (sorted) and the coarse render they were drawn from."""
        t_c = stratified_t(near, far, self.config.num_coarse, perturb, generator)
        coarse = self._render(self.coarse, rays, t_c, far, background, None, False)
        if self.config.num_fine == 0:
            return t_c, coarse
        with torch.no_grad():
            assert coarse.samples is not None
            w = coarse.samples.weights.view(len(rays), -1)  # T_i α_i of the coarse samples
            mids = 0.5 * (t_c[:, 1:] + t_c[:, :-1])
            t_f = sample_pdf(mids, w[:, 1:-1], self.config.num_fine, perturb, generator)
        return torch.sort(torch.cat([t_c, t_f.detach()], dim=-1), dim=-1).values, coarse

    @torch.no_grad()
    def static_samples(self, rays: RayBundle, background: torch.Tensor | None = None) -> StaticSamples:
        n_rays = len(rays)
        if background is None:
            background = self.default_background(n_rays, rays.origins.device, False, None)
        near, far = self.near_far(rays, self.config.near_min)
        t, _ = self._depths(rays, near, far, background, False, None)
        ridx = torch.arange(n_rays, device=t.device).repeat_interleave(t.shape[1])
        sigma, h = self.fine.trunk_features((rays.origins[:, None] + rays.dirs[:, None] * t[..., None]).reshape(-1, 3))
        sd = sigma * _deltas(t, far).reshape(-1)
        weights = transmittance(sd, ridx, n_rays) * (1.0 - torch.exp(-sd))
        return StaticSamples(ridx, weights, t.reshape(-1), h, rays.dirs[ridx],
                             background.expand(n_rays, 3) if background.dim() == 1 else background)

    def shade(self, samples: StaticSamples, image_idx: torch.Tensor, appearance: torch.Tensor | None = None
              ) -> RenderOutput:
        app = self.appearance_codes(image_idx, samples.ray_indices, appearance) if self.fine.app_dim > 0 else None
        return composite_static(samples, self.fine.color(samples.features, samples.directions, app))

    def _render(
        self,
        net: NerfMLP,
        rays: RayBundle,
        t: torch.Tensor,
        far: torch.Tensor,
        background: torch.Tensor,
        appearance: torch.Tensor | None,
        use_transient: bool,
    ) -> RenderOutput:
        n_rays, n = t.shape
        ridx = torch.arange(n_rays, device=t.device).repeat_interleave(n)
        pos = (rays.origins[:, None] + rays.dirs[:, None] * t[..., None]).reshape(-1, 3)
        dirs = rays.dirs[ridx]
        sigma, h = net.trunk_features(pos)
        app = self.appearance_codes(rays.image_idx, ridx, appearance) if net.app_dim > 0 else None
        rgb = net.color(h, dirs, app)
        transient = None
        if use_transient:
            assert self.transient_codes is not None
            transient = net.transient_outputs(h, self.transient_codes(rays.image_idx[ridx]))
        deltas = _deltas(t, far).reshape(-1)
        return composite(
            sigma, rgb, deltas, t.reshape(-1), ridx, n_rays, background, transient=transient, beta_min=self.config.beta_min
        )

