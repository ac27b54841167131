"""NeRF-W volume rendering of packed samples (static + transient), and chunked rendering of many rays.

For a ray with samples i (depth-sorted, length δ_i):
    T_i   = exp(-Σ_{j<i} (σ_j + σ^τ_j) δ_j)
    C     = Σ_i T_i (α_i c_i + α^τ_i c^τ_i)      α = 1 - exp(-σ δ)
    β     = β_min + Σ_i T_i α^τ_i β_i
and the static-only render (used at test time) drops σ^τ from T.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Callable

import torch


@dataclass
class SampleWeights:
    """Per-sample compositing weights of a batch, for sample-level losses (distortion)."""

    weights: torch.Tensor  # [S] T_i (α_i + α^τ_i)
    t_mid: torch.Tensor  # [S]
    deltas: torch.Tensor  # [S]
    ray_indices: torch.Tensor  # [S]
    num_rays: int


@dataclass
class RenderOutput:
    rgb: torch.Tensor  # [R, 3] static + transient, over the background
    rgb_static: torch.Tensor  # [R, 3] static only, over the background
    depth: torch.Tensor  # [R] expected static depth (model units along the unit ray)
    accumulation: torch.Tensor  # [R] opacity of static + transient
    accumulation_static: torch.Tensor  # [R]
    beta: torch.Tensor | None = None  # [R] uncertainty (NeRF-W), None without a transient field
    transient_rgb: torch.Tensor | None = None  # [R, 3] Σ T α^τ c^τ
    transient_alpha: torch.Tensor | None = None  # [R] Σ T α^τ
    transient_sigma: torch.Tensor | None = None  # [S] per-sample σ^τ, for the λ_u term
    num_samples: int = 0
    extras: dict[str, torch.Tensor] = field(default_factory=dict)  # e.g. the baseline's coarse render
    samples: SampleWeights | None = None  # training only: per-sample weights for the distortion loss


@dataclass
class StaticSamples:
    """The samples of a static render that get a colour, with their compositing weights T·α. The marching, the
    density and the early termination do not depend on the appearance: a render with another appearance (the
    NeRF-W protocol's fit) only shades these again."""

    ray_indices: torch.Tensor  # [S] (any order)
    weights: torch.Tensor  # [S] T_i α_i of the static field
    t_mid: torch.Tensor  # [S]
    features: torch.Tensor  # [S, G] what the colour head reads besides the direction and the appearance
    directions: torch.Tensor  # [S, 3]
    background: torch.Tensor  # [R, 3]

    @property
    def num_rays(self) -> int:
        return int(self.background.shape[0])

    def select_rays(self, rays: torch.Tensor) -> "StaticSamples":
        """The samples of rays `rays` (distinct indices), renumbered 0..len(rays)-1 in that order."""
        new_id = torch.full((self.num_rays,), -1, dtype=torch.long, device=self.ray_indices.device)
        new_id[rays] = torch.arange(len(rays), device=new_id.device)
        mapped = new_id[self.ray_indices]
        keep = torch.nonzero(mapped >= 0).squeeze(-1)
        return StaticSamples(mapped[keep], self.weights[keep], self.t_mid[keep], self.features[keep],
                             self.directions[keep], self.background[rays])

    @staticmethod
    def cat(parts: list["StaticSamples"]) -> "StaticSamples":
        """Samples of consecutive ray chunks as one set (ray indices offset by the rays before)."""
        offsets = [0]
        for p in parts[:-1]:
            offsets.append(offsets[-1] + p.num_rays)
        return StaticSamples(
            torch.cat([p.ray_indices + o for p, o in zip(parts, offsets)]),
            *(torch.cat([getattr(p, k) for p in parts]) for k in ("weights", "t_mid", "features", "directions",
                                                                   "background")))


def composite_static(samples: StaticSamples, colors: torch.Tensor) -> RenderOutput:
    """Static render of `samples` with their colours [S, 3] over their background."""
    n, ridx, w = samples.num_rays, samples.ray_indices, samples.weights
    acc = sum_per_ray(w, ridx, n)
    rgb = sum_per_ray(w[:, None] * colors, ridx, n) + (1.0 - acc[:, None]) * samples.background
    depth = sum_per_ray(w * samples.t_mid, ridx, n) / acc.clamp_min(1e-6)
    return RenderOutput(rgb=rgb, rgb_static=rgb, depth=depth, accumulation=acc, accumulation_static=acc,
                        num_samples=int(ridx.shape[0]))


def exclusive_cumsum_per_ray(values: torch.Tensor, ray_indices: torch.Tensor, num_rays: int) -> torch.Tensor:
    """Σ_{j<i} values_j within each ray (packed, ray-sorted). float64 keeps long batches exact."""
    if values.shape[0] == 0:
        return values
    v = values.double()
    inclusive = torch.cumsum(v, dim=0)
    exclusive = inclusive - v
    counts = torch.bincount(ray_indices, minlength=num_rays)
    starts = torch.cumsum(counts, dim=0) - counts
    base = exclusive[starts.clamp_max(v.shape[0] - 1)]
    return (exclusive - base[ray_indices]).to(values.dtype)


def transmittance(sigma_delta: torch.Tensor, ray_indices: torch.Tensor, num_rays: int) -> torch.Tensor:
    return torch.exp(-exclusive_cumsum_per_ray(sigma_delta, ray_indices, num_rays))


def sum_per_ray(values: torch.Tensor, ray_indices: torch.Tensor, num_rays: int) -> torch.Tensor:
    out = values.new_zeros((num_rays,) + tuple(values.shape[1:]))
    return out.index_add(0, ray_indices, values)


def composite(
    sigma: torch.Tensor,
    rgb: torch.Tensor,
    deltas: torch.Tensor,
    t_mid: torch.Tensor,
    ray_indices: torch.Tensor,
    num_rays: int,
    background: torch.Tensor,
    transient: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    beta_min: float = 0.1,
    trans_static: torch.Tensor | None = None,
    trans_full: torch.Tensor | None = None,
) -> RenderOutput:
    """NeRF-W compositing. `transient` = (σ^τ [S], c^τ [S,3], β [S]); transmittances may be precomputed."""
    background = background.expand(num_rays, 3) if background.dim() == 1 else background
    sd = sigma * deltas
    alpha = 1.0 - torch.exp(-sd)
    ts = trans_static if trans_static is not None else transmittance(sd, ray_indices, num_rays)
    w_static = ts * alpha
    acc_s = sum_per_ray(w_static, ray_indices, num_rays)
    rgb_static = sum_per_ray(w_static[:, None] * rgb, ray_indices, num_rays) + (1.0 - acc_s[:, None]) * background
    depth = sum_per_ray(w_static * t_mid, ray_indices, num_rays) / acc_s.clamp_min(1e-6)
    if transient is None:
        return RenderOutput(
            rgb=rgb_static,
            rgb_static=rgb_static,
            depth=depth,
            accumulation=acc_s,
            accumulation_static=acc_s,
            num_samples=int(sigma.shape[0]),
            samples=SampleWeights(w_static, t_mid, deltas, ray_indices, num_rays),
        )
    sigma_t, rgb_t, beta_t = transient
    alpha_t = 1.0 - torch.exp(-sigma_t * deltas)
    tf = trans_full if trans_full is not None else transmittance(sd + sigma_t * deltas, ray_indices, num_rays)
    w = tf * alpha
    w_t = tf * alpha_t
    acc = sum_per_ray(w + w_t, ray_indices, num_rays)
    t_rgb = sum_per_ray(w_t[:, None] * rgb_t, ray_indices, num_rays)
    full = sum_per_ray(w[:, None] * rgb, ray_indices, num_rays) + t_rgb + (1.0 - acc[:, None]) * background
    return RenderOutput(
        rgb=full,
        rgb_static=rgb_static,
        depth=depth,
        accumulation=acc,
        accumulation_static=acc_s,
        beta=beta_min + sum_per_ray(w_t * beta_t, ray_indices, num_rays),
        transient_rgb=t_rgb,
        transient_alpha=sum_per_ray(w_t, ray_indices, num_rays),
        transient_sigma=sigma_t,
        num_samples=int(sigma.shape[0]),
        samples=SampleWeights(w + w_t, t_mid, deltas, ray_indices, num_rays),
    )


def distortion_loss(s: SampleWeights) -> torch.Tensor:
    """Mip-NeRF 360 distortion Σ_ij w_i w_j |t_i - t_j| + Σ_i w_i² δ_i / 3, mean over rays, in O(S)."""
    if s.weights.numel() == 0:
        return s.weights.sum()
    w, t = s.weights, s.t_mid
    w_before = exclusive_cumsum_per_ray(w, s.ray_indices, s.num_rays)
    wt_before = exclusive_cumsum_per_ray(w * t, s.ray_indices, s.num_rays)
    inter = 2.0 * w * (t * w_before - wt_before)
    intra = w.square() * s.deltas / 3.0
    return (inter + intra).sum() / s.num_rays


def background_color(kind: str, num_rays: int, device: torch.device, generator: torch.Generator | None = None) -> torch.Tensor:
    """'black', 'white', 'gray' or 'random' (a random colour per ray, which pushes the scene to be opaque)."""
    if kind == "random":
        return torch.rand(num_rays, 3, generator=generator).to(device)
    value = {"black": 0.0, "white": 1.0, "gray": 0.5}.get(kind)
    if value is None:
        raise ValueError(f"unknown background {kind!r}")
    return torch.full((3,), value, device=device)


RenderFn = Callable[[slice], RenderOutput]


@torch.no_grad()
def render_chunked(render_fn: RenderFn, num_rays: int, chunk: int) -> RenderOutput:
    """Render rays [0, num_rays) in chunks (no grad) and concatenate the per-ray outputs."""
    parts = [render_fn(slice(s, min(s + chunk, num_rays))) for s in range(0, num_rays, chunk)]
    out: dict[str, object] = {}
    for f in fields(RenderOutput):
        vals = [getattr(p, f.name) for p in parts]
        if f.name == "num_samples":
            out[f.name] = sum(vals)
        elif f.name in ("transient_sigma", "samples"):
            out[f.name] = None
        elif f.name == "extras":
            keys = set().union(*[v.keys() for v in vals]) if vals else set()
            out[f.name] = {k: torch.cat([v[k] for v in vals]) for k in keys if all(k in v for v in vals)}
        else:
            out[f.name] = None if vals[0] is None else torch.cat(vals)
    return RenderOutput(**out)  # type: ignore[arg-type]
