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

import numpy as np
import torch

from services.humans.fit.config import StructureConfig
from services.humans.fit.priors import geman_mcclure
from shared.geometry.density_grid import DensityGrid, trilinear


def _gaussian_blur3d(volume: np.ndarray, std: float) -> np.ndarray:
    if std <= 0:
        return volume
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(volume, sigma=std, mode="constant").astype(np.float32)


class StructureTerm:
    """Opacity lookups and E_structure over body vertices in world coordinates."""

    def __init__(self, grid: DensityGrid, config: StructureConfig | None = None, dtype: torch.dtype = torch.float32) -> None:
        self.config = config or StructureConfig()
        opacity = 1.0 - np.exp(-np.maximum(grid.sigma.astype(np.float64), 0.0) * self.config.step_m)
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
