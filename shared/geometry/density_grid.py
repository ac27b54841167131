"""The density grid the NeRF stage writes and the human fitter reads (`nerf/density_grid.npz`).

`sigma` float32 [X,Y,Z] indexed by x,y,z in world axes (static density per world unit); `world_to_grid` 4x4
maps a world point to continuous voxel index coordinates (`sigma[i,j,k]` sits exactly at (i,j,k));
`grid_to_world` is its inverse; `quality` (optional, a JSON string) is `GridQuality`, how far the NeRF stage found
the grid fit to stand for the set's geometry.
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
from shared.geometry.conventions import project
from shared.geometry.grid_quality import GridQuality, GridQualityConfig


@dataclass(frozen=True)
class DensityGrid:
    sigma: np.ndarray  # float32 [X,Y,Z]
    world_to_grid: np.ndarray  # [4,4]
    grid_to_world: np.ndarray  # [4,4]
    quality: GridQuality | None = None

    @staticmethod
    def load(path: Path | str) -> "DensityGrid":
        p = Path(path)
        if not p.is_file():
            raise InputError(f"density grid not found: {p}")
        try:
            with np.load(p, allow_pickle=False) as data:
                arrays = {k: np.asarray(data[k]) for k in ("sigma", "world_to_grid", "grid_to_world", "quality")
                          if k in data}
            quality = GridQuality.model_validate_json(str(arrays["quality"])) if "quality" in arrays else None
        except (OSError, ValueError) as exc:
            raise InputError(f"density grid {p.name} is not a readable .npz: {exc}") from exc
        if "sigma" not in arrays or "world_to_grid" not in arrays:
            raise InputError(f"density grid {p.name} needs 'sigma' and 'world_to_grid'")
        return DensityGrid.create(arrays["sigma"], arrays["world_to_grid"], arrays.get("grid_to_world"), quality)

    @staticmethod
    def create(sigma: np.ndarray, world_to_grid: np.ndarray, grid_to_world: np.ndarray | None = None,
               quality: GridQuality | None = None) -> "DensityGrid":
        sigma = np.asarray(sigma)
        if sigma.ndim != 3 or min(sigma.shape) < 2:
            raise InputError(f"density grid sigma must be [X,Y,Z] with every side >= 2, got {sigma.shape}")
        if not np.all(np.isfinite(sigma)):
            raise InputError("density grid sigma has non-finite values")
        w2g = np.asarray(world_to_grid, dtype=np.float64)
        if w2g.shape != (4, 4) or not np.all(np.isfinite(w2g)):
            raise InputError("density grid world_to_grid must be a finite 4x4 matrix")
        g2w = np.linalg.inv(w2g) if grid_to_world is None else np.asarray(grid_to_world, dtype=np.float64)
        return DensityGrid(sigma.astype(np.float32), w2g, g2w, quality)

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
        extra = {} if self.quality is None else {"quality": np.array(self.quality.model_dump_json())}
        np.savez_compressed(path, sigma=self.sigma, world_to_grid=self.world_to_grid, grid_to_world=self.grid_to_world,
                            **extra)

    @property
    def voxel_size(self) -> np.ndarray:
        return np.linalg.norm(self.grid_to_world[:3, :3], axis=0)

    def index_to_world(self, idx: np.ndarray) -> np.ndarray:
        """World coordinates [N, 3] of (fractional) voxel indices [N, 3]."""
        idx = np.asarray(idx, dtype=np.float64)
        return idx @ self.grid_to_world[:3, :3].T + self.grid_to_world[:3, 3]

    def corners_world(self) -> np.ndarray:
        """[8,3] the world positions of the grid's corner voxel centres."""
        return self.index_to_world(np.array(np.meshgrid(*[[0, n - 1] for n in self.sigma.shape])).T.reshape(-1, 3))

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


def _in_view(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """[N] bool: world points in front of an OpenCV camera and inside its image; and their distance to it."""
    uv, z = project(K, c2w, points)
    w, h = size
    with np.errstate(invalid="ignore"):
        inside = (z > 1e-6) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    return inside, np.linalg.norm(points - c2w[:3, 3], axis=1)


def line_of_sight_opacity(grid: DensityGrid, origins: np.ndarray, targets: np.ndarray, stop: float = 0.95) -> np.ndarray:
    """[N] opacity 1 - exp(-∫σ) of the grid along each segment origin -> origin + stop·(target - origin)."""
    step = 0.5 * float(np.min(grid.voxel_size))
    seg = (targets - origins) * stop
    length = np.linalg.norm(seg, axis=1)
    n = max(1, int(np.ceil(length.max() / step))) if len(length) else 1
    t = (np.arange(n) + 0.5) / n  # midpoints, each segment cut into n equal pieces
    pts = origins[:, None] + seg[:, None] * t[None, :, None]
    sigma = sample_density(grid, pts.reshape(-1, 3)).reshape(len(origins), n).astype(np.float64)
    return 1.0 - np.exp(-(sigma * (length / n)[:, None]).sum(axis=1))


def ray_termination_depth(grid: DensityGrid, origins: np.ndarray, dirs: np.ndarray, max_t: np.ndarray,
                          opacity: float = 0.5) -> np.ndarray:
    """[N] distance along each unit ray at which the grid's accumulated opacity first reaches `opacity`
    (inf where it never does before `max_t`)."""
    step = 0.5 * float(np.min(grid.voxel_size))
    n = max(1, int(np.ceil(float(np.max(max_t)) / step)))
    out = np.full(len(origins), np.inf)
    optical = np.zeros(len(origins))
    limit = -np.log(1.0 - opacity)
    for start in range(0, n, 64):  # a stretch at a time: memory stays small for long rays
        t = (np.arange(start, min(n, start + 64)) + 0.5) * step
        pts = origins[:, None] + dirs[:, None] * t[None, :, None]
        sigma = sample_density(grid, pts.reshape(-1, 3)).reshape(len(origins), len(t)).astype(np.float64)
        sigma[t[None, :] > max_t[:, None]] = 0.0
        cum = optical[:, None] + np.cumsum(sigma * step, axis=1)
        hit = (cum >= limit) & ~np.isfinite(out)[:, None]
        first = hit.argmax(axis=1)
        rows = np.flatnonzero(hit.any(axis=1))
        out[rows] = t[first[rows]]
        optical = cum[:, -1]
        if np.isfinite(out).all():
            break
    return out


def _nearest_framing(points: np.ndarray, K: np.ndarray, c2w: np.ndarray, sizes: list[tuple[int, int]]
                     ) -> tuple[np.ndarray, np.ndarray]:
    """[N] bool: world points some camera frames; [N,3]: the centre of the nearest camera that frames each."""
    dist = np.full(len(points), np.inf)
    origin = np.zeros((len(points), 3))
    for k, c, size in zip(K, c2w, sizes):
        ok, d = _in_view(points, k, c, size)
        better = ok & (d < dist)
        dist[better], origin[better] = d[better], c[:3, 3]
    return np.isfinite(dist), origin


def assess_grid(grid: DensityGrid, K: np.ndarray, c2w: np.ndarray, sizes: list[tuple[int, int]],
                points: np.ndarray | None, config: GridQualityConfig | None = None) -> GridQuality:
    """`GridQuality` of `grid` seen by cameras K [N,3,3], c2w [N,4,4] (OpenCV, world), image sizes (w, h), with
    the sparse SfM points (world) as the surfaces they saw."""
    cfg = config or GridQualityConfig()
    rng = np.random.default_rng(cfg.seed)
    n_vox = grid.sigma.size
    pick = rng.choice(n_vox, size=min(n_vox, cfg.sample_voxels), replace=False)
    centres = grid.index_to_world(np.stack(np.unravel_index(pick, grid.sigma.shape), axis=1))
    # Seen: framed by a camera and not behind matter from the nearest one that frames it (as the points below). The
    # volume under a floor or behind a wall is never seen, whatever the NeRF holds there (a box grown below the
    # floor: seed-11 demo, 46 -> 56 % of the framed volume opaque). Framed voxels none of which is seen lie behind
    # matter at the cameras: all opaque.
    framed, origin = _nearest_framing(centres, K, c2w, sizes)
    rows = np.flatnonzero(framed)
    rows = rows[rng.choice(len(rows), size=min(len(rows), cfg.sight_voxels), replace=False)] if len(rows) else rows
    seen = np.zeros(len(pick), bool)
    for part in np.array_split(rows, max(1, len(rows) // 4096)):  # a chunk at a time: sight lines are long
        seen[part] = line_of_sight_opacity(grid, origin[part], centres[part]) <= 0.5
    opaque = grid.sigma.reshape(-1)[pick] >= grid.opacity_level(cfg.voxel_opacity)
    opaque_seen = float(opaque[seen].mean()) if seen.any() else float(framed.any())
    hidden, checked = None, 0
    if points is not None and len(points):
        pts = np.asarray(points, float).reshape(-1, 3)
        pts = pts[inside_grid(grid, pts)]
        pts = pts[rng.choice(len(pts), size=min(len(pts), cfg.sample_points), replace=False)] if len(pts) else pts
        pts_framed, pts_origin = _nearest_framing(pts, K, c2w, sizes)
        checked = int(pts_framed.sum())
        if checked:
            hidden = float((line_of_sight_opacity(grid, pts_origin[pts_framed], pts[pts_framed]) > 0.5).mean())
    if not framed.any():
        trusted, reason = False, ("no grid voxel inside any camera's view: wrong intrinsics or image sizes, or the "
                                  "cameras outside the grid or facing away from it")
    elif hidden is not None and checked >= cfg.min_points and hidden > cfg.max_points_hidden:
        trusted, reason = False, (f"{hidden:.0%} of {checked} sparse points are hidden behind density from their "
                                  f"nearest camera (at most {cfg.max_points_hidden:.0%}): fog or floaters")
    elif opaque_seen > cfg.max_opaque_seen:
        trusted, reason = False, (f"{opaque_seen:.0%} of the volume the cameras see is opaque (at most "
                                  f"{cfg.max_opaque_seen:.0%}): fog")
    else:
        trusted, reason = True, (f"{opaque_seen:.0%} of the seen volume opaque"
                                 + ("" if hidden is None else f", {hidden:.0%} of {checked} sparse points hidden"))
    return GridQuality(opaque_seen=opaque_seen, voxels_seen=int(seen.sum()), points_hidden=hidden,
                       points_checked=checked, trusted=trusted, reason=reason)


def inside_grid(grid: DensityGrid, points: np.ndarray) -> np.ndarray:
    """[N] bool: world points inside the grid's box (within half a voxel of the outermost centres)."""
    idx = np.asarray(points, np.float64).reshape(-1, 3) @ grid.world_to_grid[:3, :3].T + grid.world_to_grid[:3, 3]
    return np.all((idx >= -0.5) & (idx <= np.asarray(grid.sigma.shape) - 0.5), axis=1)
