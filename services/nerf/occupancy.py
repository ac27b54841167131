"""Occupancy grid over model space [-1, 1]^3 and the empty-space-skipping ray marcher."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from services.nerf.config import OccupancyConfig

DensityFn = Callable[[torch.Tensor], torch.Tensor]


class OccupancyGrid(nn.Module):
    """Per-cell EMA of static density and the boolean field of occupied cells (kept in the checkpoint)."""

    def __init__(self, config: OccupancyConfig, box_min: torch.Tensor, box_max: torch.Tensor, step_size: float) -> None:
        super().__init__()
        self.config = config
        self.step_size = step_size
        r = config.resolution
        centers = self._cell_centers(r)
        inside = ((centers >= box_min - 1.0 / r) & (centers <= box_max + 1.0 / r)).all(dim=-1)
        self.register_buffer("inside_box", inside)
        self.register_buffer("density", torch.zeros(r**3))
        self.register_buffer("occupied", inside.clone())  # everything in the box is occupied until the first update
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))

    @staticmethod
    def _cell_centers(r: int) -> torch.Tensor:
        ax = (torch.arange(r, dtype=torch.float32) + 0.5) / r * 2.0 - 1.0
        grid = torch.stack(torch.meshgrid(ax, ax, ax, indexing="ij"), dim=-1)
        return grid.reshape(-1, 3)

    @property
    def density_threshold(self) -> float:
        # opacity 1 - exp(-σ·Δ) below `opacity_threshold`  <=>  σ < -log(1 - thr) / Δ
        return -math.log(1.0 - self.config.opacity_threshold) / self.step_size

    def cell_index(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r = self.config.resolution
        ijk = ((points + 1.0) * 0.5 * r).floor().long()
        valid = ((ijk >= 0) & (ijk < r)).all(dim=-1)
        ijk = ijk.clamp(0, r - 1)
        return (ijk[..., 0] * r + ijk[..., 1]) * r + ijk[..., 2], valid

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """True where a model-space point lies in an occupied cell."""
        flat, valid = self.cell_index(points)
        return self.occupied[flat] & valid

    @torch.no_grad()
    def update(self, step: int, density_fn: DensityFn, generator: torch.Generator | None = None) -> bool:
        """EMA update from the static density at one jittered point per cell; returns whether it ran."""
        cfg = self.config
        if step < cfg.start_step or step % cfg.update_every != 0:
            return False
        r = cfg.resolution
        device = self.density.device
        cells = torch.nonzero(self.inside_box).squeeze(-1)
        if step >= cfg.warmup_steps and cfg.subset_fraction < 1.0:
            n = max(1, int(len(cells) * cfg.subset_fraction))
            pick = torch.randint(len(cells), (n,), generator=generator, device="cpu").to(device)
            occupied_cells = torch.nonzero(self.occupied & self.inside_box).squeeze(-1)
            cells = torch.cat([cells[pick], occupied_cells]).unique()
        i = cells // (r * r)
        j = (cells // r) % r
        k = cells % r
        jitter = torch.rand(len(cells), 3, generator=generator, device="cpu").to(device)
        pts = (torch.stack([i, j, k], dim=-1).float() + jitter) / r * 2.0 - 1.0
        sigma = torch.cat([density_fn(chunk).float() for chunk in pts.split(cfg.eval_chunk)])
        decayed = self.density[cells] * cfg.ema_decay
        self.density[cells] = torch.maximum(decayed, sigma)
        mean_density = self.density[self.inside_box].mean().item()
        self.occupied = (self.density > min(self.density_threshold, mean_density)) & self.inside_box
        self.updates += 1
        return True

    def occupied_fraction(self) -> float:
        return float(self.occupied.sum().item() / max(1, int(self.inside_box.sum().item())))


@dataclass
class PackedSamples:
    """Samples of many rays, sorted by ray then by depth; `ray_indices[s]` names the ray of sample s."""

    positions: torch.Tensor  # [S, 3] model space
    directions: torch.Tensor  # [S, 3]
    t_mid: torch.Tensor  # [S]
    deltas: torch.Tensor  # [S]
    ray_indices: torch.Tensor  # [S] int64
    num_rays: int

    @property
    def num_samples(self) -> int:
        return int(self.t_mid.shape[0])

    def select(self, idx: torch.Tensor) -> "PackedSamples":
        """A subset (indices in increasing order keep the ray-sorted layout)."""
        return PackedSamples(
            self.positions[idx], self.directions[idx], self.t_mid[idx], self.deltas[idx], self.ray_indices[idx], self.num_rays
        )


def march_rays(
    origins: torch.Tensor,
    dirs: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    step_size: float,
    grid: OccupancyGrid | None = None,
    perturb: bool = False,
    generator: torch.Generator | None = None,
    max_candidates: int = 1 << 22,
    keep_from: torch.Tensor | None = None,
) -> PackedSamples:
    """Fixed-step marching in model space; only samples inside occupied cells are kept, and those at or past
    `keep_from` ([R], a distance along each ray) whatever the grid says."""
    n_rays = origins.shape[0]
    span = (far - near).clamp_min(0.0)
    n_steps = int(math.ceil(float(span.max().item()) / step_size)) if n_rays > 0 else 0
    if n_rays == 0 or n_steps == 0:
        return _empty_samples(origins, n_rays)
    rays_per_chunk = max(1, max_candidates // n_steps)
    chunks = []
    for start in range(0, n_rays, rays_per_chunk):
        sl = slice(start, start + rays_per_chunk)
        chunks.append(
            _march_chunk(origins[sl], dirs[sl], near[sl], far[sl], step_size, n_steps, grid, perturb, generator, start,
                         None if keep_from is None else keep_from[sl])
        )
    return PackedSamples(
        positions=torch.cat([c[0] for c in chunks]),
        directions=torch.cat([c[1] for c in chunks]),
        t_mid=torch.cat([c[2] for c in chunks]),
        deltas=torch.cat([c[3] for c in chunks]),
        ray_indices=torch.cat([c[4] for c in chunks]),
        num_rays=n_rays,
    )


def march_segment(
    origins: torch.Tensor,
    dirs: torch.Tensor,
    start: torch.Tensor,
    far: torch.Tensor,
    step_size: float,
    n_steps: int,
    grid: OccupancyGrid | None = None,
) -> PackedSamples:
    """The next `n_steps` unperturbed steps of each ray from `start` (a whole number of steps past its near):
    the same sample positions `march_rays` gives that stretch of the ray."""
    pos, d, t_mid, deltas, ridx = _march_chunk(origins, dirs, start, far, step_size, n_steps, grid, False, None, 0)
    return PackedSamples(pos, d, t_mid, deltas, ridx, int(origins.shape[0]))


def _march_chunk(
    origins: torch.Tensor,
    dirs: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    step_size: float,
    n_steps: int,
    grid: OccupancyGrid | None,
    perturb: bool,
    generator: torch.Generator | None,
    ray_offset: int,
    keep_from: torch.Tensor | None = None,
) -> tuple[torch.Tensor, ...]:
    device = origins.device
    if perturb:
        offset = torch.rand(origins.shape[0], 1, generator=generator, device="cpu").to(device)
    else:
        offset = torch.full((origins.shape[0], 1), 0.5, device=device)
    steps = torch.arange(n_steps, device=device, dtype=origins.dtype)
    t = near[:, None] + (steps[None] + offset) * step_size  # [R, N] sample midpoints
    keep = t < far[:, None]
    ray_id, step_id = torch.nonzero(keep, as_tuple=True)
    t_mid = t[ray_id, step_id]
    pos = origins[ray_id] + dirs[ray_id] * t_mid[:, None]
    if grid is not None:
        occ = grid.query(pos)
        if keep_from is not None:
            occ = occ | (t_mid >= keep_from[ray_id])
        ray_id, t_mid, pos = ray_id[occ], t_mid[occ], pos[occ]
    deltas = torch.full_like(t_mid, step_size)
    return pos, dirs[ray_id], t_mid, deltas, ray_id + ray_offset


def _empty_samples(origins: torch.Tensor, n_rays: int) -> PackedSamples:
    z = origins.new_zeros(0)
    return PackedSamples(
        positions=origins.new_zeros(0, 3),
        directions=origins.new_zeros(0, 3),
        t_mid=z,
        deltas=z,
        ray_indices=torch.zeros(0, dtype=torch.long, device=origins.device),
        num_rays=n_rays,
    )
