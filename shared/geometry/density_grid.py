"""The density grid the NeRF stage writes and the human fitter reads (`nerf/density_grid.npz`).

`sigma` float32 [X,Y,Z] indexed by x,y,z in world axes (static density per world unit); `world_to_grid` 4x4
maps a world point to continuous voxel index coordinates (`sigma[i,j,k]` sits exactly at (i,j,k));
`grid_to_world` is its inverse.
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
import torch

from shared.errors import InputError


@dataclass(frozen=True)
class DensityGrid:
    sigma: np.ndarray  # float32 [X,Y,Z]
    world_to_grid: np.ndarray  # [4,4]
    grid_to_world: np.ndarray  # [4,4]

    @staticmethod
    def load(path: Path | str) -> "DensityGrid":
        p = Path(path)
        if not p.is_file():
            raise InputError(f"density grid not found: {p}")
        try:
            with np.load(p, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k]) for k in ("sigma", "world_to_grid", "grid_to_world") if k in data}
        except (OSError, ValueError) as exc:
            raise InputError(f"density grid {p.name} is not a readable .npz: {exc}") from exc
        if "sigma" not in arrays or "world_to_grid" not in arrays:
            raise InputError(f"density grid {p.name} needs 'sigma' and 'world_to_grid'")
        return DensityGrid.create(arrays["sigma"], arrays["world_to_grid"], arrays.get("grid_to_world"))

    @staticmethod
    def create(sigma: np.ndarray, world_to_grid: np.ndarray, grid_to_world: np.ndarray | None = None) -> "DensityGrid":
        sigma = np.asarray(sigma)
        if sigma.ndim != 3 or min(sigma.shape) < 2:
            raise InputError(f"density grid sigma must be [X,Y,Z] with every side >= 2, got {sigma.shape}")
        if not np.all(np.isfinite(sigma)):
            raise InputError("density grid sigma has non-finite values")
        w2g = np.asarray(world_to_grid, dtype=np.float64)
        if w2g.shape != (4, 4) or not np.all(np.isfinite(w2g)):
            raise InputError("density grid world_to_grid must be a finite 4x4 matrix")
        g2w = np.linalg.inv(w2g) if grid_to_world is None else np.asarray(grid_to_world, dtype=np.float64)
        return DensityGrid(sigma.astype(np.float32), w2g, g2w)

    @staticmethod
    def from_box(box_min: np.ndarray, box_max: np.ndarray, voxel_m: float, sigma: np.ndarray | None = None
                 ) -> "DensityGrid":
        """An axis-aligned grid over [box_min, box_max] (world), all free unless `sigma` is given."""
        lo, hi = np.asarray(box_min, float), np.asarray(box_max, float)
        shape = tuple(int(np.ceil((h - l) / voxel_m)) + 1 for l, h in zip(lo, hi))
        w2g = np.eye(4)
        w2g[:3, :3] /= voxel_m
        w2g[:3, 3] = -lo / voxel_m
        return DensityGrid.create(np.zeros(shape, np.float32) if sigma is None else sigma, w2g)

    def save(self, path: Path | str) -> None:
        np.savez_compressed(path, sigma=self.sigma, world_to_grid=self.world_to_grid, grid_to_world=self.grid_to_world)

    @property
    def voxel_size(self) -> np.ndarray:
        return np.linalg.norm(self.grid_to_world[:3, :3], axis=0)

    def index_to_world(self, idx: np.ndarray) -> np.ndarray:
        """World coordinates [N, 3] of (fractional) voxel indices [N, 3]."""
        idx = np.asarray(idx, dtype=np.float64)
        return idx @ self.grid_to_world[:3, :3].T + self.grid_to_world[:3, 3]

    def voxel_centers_world(self) -> np.ndarray:
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.sigma.shape], indexing="ij"), -1).reshape(-1, 3)
        return self.index_to_world(idx)

    def opacity_level(self, opacity: float = 0.5) -> float:
        """The density (per world unit) at which one voxel length (the smallest side) is `opacity` opaque:
        1 - exp(-sigma L) = opacity."""
        if not 0.0 < opacity < 1.0:
            raise ValueError(f"opacity must be in (0, 1), got {opacity}")
        return -math.log(1.0 - opacity) / float(np.min(self.voxel_size))


def read_grid_header(source: Path | str | BinaryIO) -> tuple[tuple[int, ...], np.ndarray]:
    """sigma's shape and world_to_grid of a saved grid, without decompressing sigma."""
    try:
        with zipfile.ZipFile(source) as zf:
            with zf.open("sigma.npy") as fh:
                version = np.lib.format.read_magic(fh)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, _ = read(fh)
            with zf.open("world_to_grid.npy") as fh:
                w2g = np.lib.format.read_array(fh, allow_pickle=False)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as exc:
        raise InputError(f"density grid is not a readable .npz with sigma and world_to_grid: {exc}") from exc
    return tuple(int(n) for n in shape), np.asarray(w2g, dtype=np.float64)


def trilinear(volume: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Sample volume [X,Y,Z] at continuous index coordinates [...,3]; corners outside count 0.
    Differentiable in coords."""
    sx, sy, sz = volume.shape
    c0 = torch.floor(coords)
    f = coords - c0
    c0 = c0.long()
    out = coords.new_zeros(coords.shape[:-1])
    for dx in (0, 1):
        wx = f[..., 0] if dx else 1 - f[..., 0]
        ix = c0[..., 0] + dx
        for dy in (0, 1):
            wy = f[..., 1] if dy else 1 - f[..., 1]
            iy = c0[..., 1] + dy
            for dz in (0, 1):
                wz = f[..., 2] if dz else 1 - f[..., 2]
                iz = c0[..., 2] + dz
                inside = (ix >= 0) & (ix < sx) & (iy >= 0) & (iy < sy) & (iz >= 0) & (iz < sz)
                val = volume[ix.clamp(0, sx - 1), iy.clamp(0, sy - 1), iz.clamp(0, sz - 1)]
                out = out + torch.where(inside, val, torch.zeros_like(val)) * wx * wy * wz
    return out


def sample_density(grid: DensityGrid, world_points: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Trilinear σ at world points [..., 3]; 0 outside the grid's box.

    Exact at voxel centres, linear between them, the border value over the half voxel between the outermost
    centres and the box faces. Torch input gives a torch output differentiable in the points.
    """
    if isinstance(world_points, torch.Tensor):
        pts = world_points
        w2g = torch.as_tensor(grid.world_to_grid, dtype=pts.dtype, device=pts.device)
        shape = torch.as_tensor(grid.sigma.shape, dtype=pts.dtype, device=pts.device)
        idx = pts @ w2g[:3, :3].T + w2g[:3, 3]
        inside = ((idx >= -0.5) & (idx <= shape - 0.5)).all(dim=-1)
        sigma = torch.as_tensor(grid.sigma, dtype=pts.dtype, device=pts.device)
        out = trilinear(sigma, torch.minimum(idx.clamp_min(0.0), shape - 1))
        return torch.where(inside, out, torch.zeros_like(out))
    p = np.asarray(world_points, dtype=np.float64)
    idx = p @ grid.world_to_grid[:3, :3].T + grid.world_to_grid[:3, 3]
    shape = np.asarray(grid.sigma.shape)
    inside = np.all((idx >= -0.5) & (idx <= shape - 0.5), axis=-1)
    idx = np.clip(idx, 0.0, shape - 1)
    i0 = np.minimum(np.floor(idx).astype(np.int64), np.maximum(shape - 2, 0))
    f = idx - i0
    out = np.zeros(idx.shape[:-1])
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner)
        w = np.prod(np.where(c == 1, f, 1.0 - f), axis=-1)
        j = np.minimum(i0 + c, shape - 1)
        out += w * grid.sigma[j[..., 0], j[..., 1], j[..., 2]]
    return np.where(inside, out, 0.0).astype(np.float32)
