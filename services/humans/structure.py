"""E_structure: keep bodies out of the set's occupied space, read from the NeRF's density grid.

Grid file (`density_grid.npz`, written by the NeRF stage): `sigma` float32 [X,Y,Z] indexed by x,y,z in
world axes; `world_to_grid` 4x4 maps a world point to continuous voxel index coordinates (the value
`sigma[i,j,k]` sits at exactly (i,j,k)); `grid_to_world` its inverse.

sigma~(v) = 1 - exp(-sigma(v) * step_m) is the opacity of one `step_m` step at a body vertex v (0 in
free space, ~1 inside solid matter), sampled trilinearly (points outside the grid read as free).
E_structure = GM(sum_v sigma~(v)) with the normalised Geman-McClure x^2/(x^2 + rho^2), rho in
vertices: a few vertices grazing a surface cost little, a body deep in a sofa saturates at 1 rather
than dominating the fit when the NeRF is wrong. The opacity grid can be blurred (`blur_voxels`) so
vertices deep inside a uniform block still get a gradient towards the nearest free space.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, Field

from services.humans.priors import geman_mcclure
from shared.errors import InputError


class StructureConfig(BaseModel):
    step_m: float = Field(0.02, gt=0.0)  # opacity step length
    rho_vertices: float = Field(20.0, gt=0.0)  # Geman-McClure scale, in vertices fully inside matter
    blur_voxels: float = Field(1.0, ge=0.0)  # Gaussian blur of the opacity grid (std, voxels); 0 = none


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
                arrays = {k: np.asarray(data[k]) for k in ("sigma", "world_to_grid") if k in data}
                if "grid_to_world" in data:
                    arrays["grid_to_world"] = np.asarray(data["grid_to_world"])
        except (OSError, ValueError) as exc:
            raise InputError(f"density grid {p.name} is not a readable .npz: {exc}") from exc
        if "sigma" not in arrays or "world_to_grid" not in arrays:
            raise InputError(f"density grid {p.name} needs 'sigma' and 'world_to_grid'")
        w2g = arrays["world_to_grid"].astype(np.float64)
        g2w = arrays.get("grid_to_world")
        return DensityGrid.create(arrays["sigma"], w2g, None if g2w is None else g2w.astype(np.float64))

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
        return DensityGrid(np.maximum(sigma.astype(np.float32), 0.0), w2g, g2w)

    @staticmethod
    def from_box(box_min: np.ndarray, box_max: np.ndarray, voxel_m: float, sigma: np.ndarray | None = None) -> "DensityGrid":
        """An axis-aligned grid over [box_min, box_max] (world), all free unless `sigma` is given."""
        lo, hi = np.asarray(box_min, float), np.asarray(box_max, float)
        shape = tuple(int(np.ceil((h - l) / voxel_m)) + 1 for l, h in zip(lo, hi))
        w2g = np.eye(4)
        w2g[:3, :3] /= voxel_m
        w2g[:3, 3] = -lo / voxel_m
        s = np.zeros(shape, np.float32) if sigma is None else sigma
        return DensityGrid.create(s, w2g)

    def save(self, path: Path | str) -> None:
        np.savez_compressed(path, sigma=self.sigma, world_to_grid=self.world_to_grid, grid_to_world=self.grid_to_world)

    def voxel_centers_world(self) -> np.ndarray:
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.sigma.shape], indexing="ij"), -1).reshape(-1, 3)
        return idx @ self.grid_to_world[:3, :3].T + self.grid_to_world[:3, 3]


def trilinear(volume: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Sample volume [X,Y,Z] at continuous index coordinates [...,3]; 0 outside. Differentiable in coords."""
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


def _gaussian_blur3d(volume: np.ndarray, std: float) -> np.ndarray:
    if std <= 0:
        return volume
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(volume, sigma=std, mode="constant").astype(np.float32)


class StructureTerm:
    """Opacity lookups and E_structure over body vertices in world coordinates."""

    def __init__(self, grid: DensityGrid, config: StructureConfig | None = None, dtype: torch.dtype = torch.float32) -> None:
        self.config = config or StructureConfig()
        opacity = 1.0 - np.exp(-grid.sigma.astype(np.float64) * self.config.step_m)
        self._sharp = torch.as_tensor(opacity.astype(np.float32), dtype=dtype)
        self._smooth = torch.as_tensor(_gaussian_blur3d(opacity.astype(np.float32), self.config.blur_voxels), dtype=dtype)
        self._w2g = torch.as_tensor(grid.world_to_grid, dtype=dtype)
        self.grid = grid

    def to_grid(self, points: torch.Tensor) -> torch.Tensor:
        return points @ self._w2g[:3, :3].T + self._w2g[:3, 3]

    def opacity(self, points: torch.Tensor, smooth: bool = False) -> torch.Tensor:
        """sigma~ at world points [...,3] -> [...]. `smooth` reads the blurred grid (used for gradients)."""
        return trilinear(self._smooth if smooth else self._sharp, self.to_grid(points))

    def energy(self, vertices: torch.Tensor) -> torch.Tensor:
        """E_structure per body: vertices [B,V,3] -> [B] in [0,1)."""
        total = self.opacity(vertices, smooth=True).sum(-1)
        return geman_mcclure(total, self.config.rho_vertices)

    def inside_count(self, vertices: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
        """Vertices [B,V,3] whose (sharp) opacity exceeds `threshold` -> [B]."""
        with torch.no_grad():
            return (self.opacity(vertices) > threshold).sum(-1)
