"""Models: the common interface the trainer drives, and the hash-grid NeRF-W with occupancy-grid sampling."""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
import torch
from torch import nn

from services.nerf.config import HashModelConfig
from services.nerf.data import DepthRays, RayBundle
from services.nerf.fields import NerfWField
from services.nerf.occupancy import OccupancyGrid, PackedSamples, march_rays, march_segment
from services.nerf.renderer import (RenderOutput, SampleWeights, StaticSamples, background_color, composite,
                                    composite_static, exclusive_cumsum_per_ray, sum_per_ray, transmittance)
from services.nerf.scene_box import ray_aabb
from shared.contracts.scene import SceneBox


class NerfModel(nn.Module):
    """What the trainer, the appearance protocol and the exporters need from a model."""

    scene_box: SceneBox
    train_background: str = "random"
    eval_background: str = "black"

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
        """Render rays. `appearance` ([A] or [R, A]) replaces the per-image embedding (held-out views)."""
        raise NotImplementedError

    def on_train_step(self, step: int, generator: torch.Generator | None = None) -> None:
        """Called before every training step (occupancy-grid updates)."""

    def static_samples(self, rays: RayBundle, background: torch.Tensor | None = None) -> StaticSamples:
        """The samples a static render (eval mode, no gradient) colours, with their weights; `shade` colours them.
        A static render is `shade(static_samples(rays), ...)`."""
        raise NotImplementedError

    def shade(self, samples: StaticSamples, image_idx: torch.Tensor, appearance: torch.Tensor | None = None
              ) -> RenderOutput:
        """Static render of `samples` with each ray's image appearance or `appearance` ([A] or [R, A]); gradients
        reach the colour head and the appearance."""
        raise NotImplementedError

    def param_groups(self, lr: float) -> list[dict]:
        raise NotImplementedError

    def depth_weights(self, rays: DepthRays, band: torch.Tensor, generator: torch.Generator | None = None
                      ) -> SampleWeights:
        """Static weights T·α (with gradient) of depth rays up to the far end of each point's band
        [depth - band, depth + band]; every sample in the band is kept, empty cells or not."""
        raise NotImplementedError

    def static_density(self, x_model: torch.Tensor) -> torch.Tensor:
        """Static σ (per model unit) at model-space points [N, 3]."""
        raise NotImplementedError

    def appearance_embedding(self) -> nn.Embedding | None:
        raise NotImplementedError

    def mean_appearance(self) -> torch.Tensor | None:
        emb = self.appearance_embedding()
        return None if emb is None else emb.weight.detach().mean(dim=0)

    def box_tensors(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        lo, hi = self.scene_box.model_aabb()
        return (
            torch.as_tensor(lo, dtype=torch.float32, device=device),
            torch.as_tensor(hi, dtype=torch.float32, device=device),
        )

    def near_far(self, rays: RayBundle, near_min: float) -> tuple[torch.Tensor, torch.Tensor]:
        lo, hi = self.box_tensors(rays.origins.device)
        near, far, _ = ray_aabb(rays.origins, rays.dirs, lo, hi, near_min)
        return near, far

    def default_background(self, n_rays: int, device: torch.device, perturb: bool,
                           generator: torch.Generator | None) -> torch.Tensor:
        """The training background while sampling is perturbed (training), the evaluation one otherwise."""
        return background_color(self.train_background if perturb else self.eval_background, n_rays, device, generator)

    def appearance_codes(self, image_idx: torch.Tensor, sample_rays: torch.Tensor,
                         override: torch.Tensor | None) -> torch.Tensor | None:
        """Per-sample appearance: each ray's image embedding, or `override` ([A], or [R, A] per ray)."""
        emb = self.appearance_embedding()
        if emb is None:
            return None
        if override is None:
            return emb(image_idx[sample_rays])
        if override.dim() == 1:
            return override[None].expand(sample_rays.shape[0], -1)
        return override[sample_rays]


@contextmanager
def evaluating(model: nn.Module) -> Iterator[nn.Module]:
    """`model` in eval mode for the block, then back in the mode it was in."""
    was_training = model.training
    model.eval()
    try:
        yield model
    finally:
        model.train(was_training)


class NerfWHashModel(NerfModel):
    """NeRF-W on a hash grid; samples come from an occupancy-grid marcher (Instant-NGP style)."""

    def __init__(self, config: HashModelConfig, num_images: int, scene_box: SceneBox) -> None:
        super().__init__()
        self.config = config
        self.scene_box = scene_box
        self.train_background = config.train_background
        self.eval_background = config.eval_background
        self.field = NerfWField(config.field, num_images)
        self.step_size = 2.0 * math.sqrt(3.0) / config.steps_per_diagonal
        lo, hi = (torch.as_tensor(v, dtype=torch.float32) for v in scene_box.model_aabb())
        self.grid = OccupancyGrid(config.occupancy, lo, hi, self.step_size)
        self.register_buffer("train_step", torch.zeros((), dtype=torch.int64))
        self._prepass_skip_until = -1

    @property
    def transient_active(self) -> bool:
        return self.field.transient is not None and int(self.train_step) >= self.config.transient_start_step

    def static_density(self, x_model: torch.Tensor) -> torch.Tensor:
        return self.field.static.density(x_model)[0]

    def appearance_embedding(self) -> nn.Embedding | None:
        return self.field.appearance if self.config.field.appearance_dim > 0 else None

    def on_train_step(self, step: int, generator: torch.Generator | None = None) -> None:
        self.train_step.fill_(step)
        self.grid.update(step, self.static_density, generator)

    def param_groups(self, lr: float) -> list[dict]:
        enc = list(self.field.static.encoding.parameters())
        emb = [self.field.appearance.weight]
        if self.field.transient_codes is not None:
            emb.append(self.field.transient_codes.weight)
        taken = {id(p) for p in enc + emb}
        nets = [p for p in self.field.parameters() if id(p) not in taken]
        return [
            {"params": enc, "lr": lr, "weight_decay": 0.0, "name": "encoding"},
            {"params": nets, "lr": lr, "weight_decay": 1e-6, "name": "networks"},
            # Slow embeddings: fast ones soak up per-image detail the 3D field should explain.
            {"params": emb, "lr": lr * self.config.embedding_lr_factor, "weight_decay": 0.0, "name": "embeddings"},
        ]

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
        use_transient = with_transient and appearance is None and self.transient_active
        if not self.training and not use_transient and self.config.render_segment_steps > 0:
            return self.shade(self.static_samples(rays, background), rays.image_idx, appearance)
        near, far = self.near_far(rays, self.config.near_min)
        samples = march_rays(rays.origins, rays.dirs, near, far, self.step_size, self.grid, perturb, generator)
        if self._prepass_due() and samples.num_samples > 0:
            keep = self._prepass_keep(samples, n_rays)
            if keep.shape[0] > self.config.prepass_max_keep * samples.num_samples and self.training:
                self._prepass_skip_until = int(self.train_step) + self.config.prepass_retry
            samples = samples.select(keep)
        ridx = samples.ray_indices
        sigma, geo = self.field.static.density(samples.positions)
        transient = None
        sd = sigma * samples.deltas
        trans_static = transmittance(sd, ridx, n_rays)
        trans_full = None
        if use_transient:
            assert self.field.transient is not None and self.field.transient_codes is not None
            transient = self.field.transient(geo, self.field.transient_codes(rays.image_idx[ridx]))
            trans_full = transmittance(sd + transient[0] * samples.deltas, ridx, n_rays)
        # Early ray termination: the static colour net only runs where light still arrives.
        alive = torch.nonzero(trans_static.detach() > self.config.early_stop_eps).squeeze(-1)
        app = self.appearance_codes(rays.image_idx, ridx[alive], appearance)
        colors = self.field.static.color(geo[alive], samples.directions[alive], app)
        rgb = colors.new_zeros(samples.num_samples, 3).index_copy(0, alive, colors)
        return composite(
            sigma,
            rgb,
            samples.deltas,
            samples.t_mid,
            ridx,
            n_rays,
            background,
            transient=transient,
            beta_min=self.config.field.beta_min,
            trans_static=trans_static,
            trans_full=trans_full,
        )

    def depth_weights(self, rays: DepthRays, band: torch.Tensor, generator: torch.Generator | None = None
                      ) -> SampleWeights:
        lo, hi = self.box_tensors(rays.origins.device)
        near, far, _ = ray_aabb(rays.origins, rays.dirs, lo, hi, self.config.near_min)
        far = torch.minimum(far, rays.depth + band)
        s = march_rays(rays.origins, rays.dirs, near, far, self.step_size, self.grid, True, generator,
                       keep_from=rays.depth - band)
        sd = self.field.static.density(s.positions)[0] * s.deltas
        weights = transmittance(sd, s.ray_indices, len(rays)) * (1.0 - torch.exp(-sd))
        return SampleWeights(weights, s.t_mid, s.deltas, s.ray_indices, len(rays))

    def _prepass_due(self) -> bool:
        mode = self.config.density_prepass
        if mode == "auto" and self.training:
            return int(self.train_step) >= self._prepass_skip_until
        return mode != "off"

    @torch.no_grad()
    def _prepass_keep(self, samples: PackedSamples, n_rays: int) -> torch.Tensor:
        """Samples that matter: light still arrives (T > eps) and the static field is not empty there."""
        sd = torch.cat([self.static_density(c) for c in samples.positions.split(1 << 18)]) * samples.deltas
        trans = transmittance(sd, samples.ray_indices, n_rays)
        alpha = 1.0 - torch.exp(-sd)
        return torch.nonzero((trans > self.config.early_stop_eps) & (alpha > self.config.prune_alpha)).squeeze(-1)

    def shade(self, samples: StaticSamples, image_idx: torch.Tensor, appearance: torch.Tensor | None = None
              ) -> RenderOutput:
        app = self.appearance_codes(image_idx, samples.ray_indices, appearance)
        return composite_static(samples, self.field.static.color(samples.features, samples.directions, app))

    @torch.no_grad()
    def static_samples(self, rays: RayBundle, background: torch.Tensor | None = None) -> StaticSamples:
        """Static marching with early ray termination: march `render_segment_steps` steps of every live ray (0: the
        whole ray at once), drop the rays whose transmittance fell below `early_stop_eps`, go on with the rest. The
        samples and the density are those of training; only samples that matter (T > eps, α > prune_alpha) are
        kept for a colour."""
        cfg = self.config
        n_rays, device = len(rays), rays.origins.device
        if background is None:
            background = self.default_background(n_rays, device, False, None)
        near, far = self.near_far(rays, cfg.near_min)
        log_t = torch.zeros(n_rays, device=device)  # Σ σδ so far, per ray
        total_steps = int(math.ceil(float((far - near).clamp_min(0.0).max().item()) / self.step_size)) if n_rays else 0
        alive = torch.nonzero(far > near).squeeze(-1)
        seg, k0 = cfg.render_segment_steps or max(total_steps, 1), 0
        max_log_t = -math.log(cfg.early_stop_eps) if cfg.early_stop_eps > 0 else math.inf
        parts: list[tuple[torch.Tensor, ...]] = []
        while alive.numel() > 0 and k0 < total_steps:
            start = near[alive] + k0 * self.step_size
            s = march_segment(rays.origins[alive], rays.dirs[alive], start, far[alive], self.step_size, seg, self.grid)
            if s.num_samples > 0:
                n_alive = int(alive.numel())
                sigma, geo = self.field.static.density(s.positions)
                sd = sigma * s.deltas
                trans = torch.exp(-(exclusive_cumsum_per_ray(sd, s.ray_indices, n_alive) + log_t[alive][s.ray_indices]))
                alpha = 1.0 - torch.exp(-sd)
                keep = torch.nonzero((trans > cfg.early_stop_eps) & (alpha > cfg.prune_alpha)).squeeze(-1)
                log_t[alive] += sum_per_ray(sd, s.ray_indices, n_alive)
                parts.append((alive[s.ray_indices[keep]], (trans * alpha)[keep], s.t_mid[keep], geo[keep],
                              s.directions[keep]))
            k0 += seg
            alive = alive[(log_t[alive] < max_log_t) & (near[alive] + k0 * self.step_size < far[alive])]
        background = background.expand(n_rays, 3) if background.dim() == 1 else background
        if not parts:
            z = rays.origins.new_zeros(0)
            return StaticSamples(torch.zeros(0, dtype=torch.long, device=device), z, z,
                                 rays.origins.new_zeros(0, self.config.field.geo_feat_dim), rays.origins.new_zeros(0, 3),
                                 background)
        return StaticSamples(*(torch.cat(c) for c in zip(*parts)), background)  # type: ignore[call-arg]
