"""Input encodings: multi-resolution hash grid (Instant-NGP), dense multi-resolution grid, SH, Fourier.

Positions given to the grids are in [0, 1]^3. A level of resolution N has (N+1)^3 vertices at
`i / N`; features are trilinearly interpolated, so the encoding equals the stored vertex
feature exactly at a vertex. Levels whose (N+1)^3 vertices fit in the table are stored densely
and sampled with `grid_sample` (one fused C++/CUDA kernel, much faster on CPU than gathers);
the finer levels are hashed with the Instant-NGP spatial hash and gathered in one vectorised
`index_select` over all hashed levels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from services.nerf.config import HashGridConfig

HASH_PRIMES = (1, 2654435761, 805459861)


def level_resolutions(num_levels: int, base_resolution: int, max_resolution: int) -> list[int]:
    if num_levels == 1:
        return [base_resolution]
    growth = math.exp((math.log(max_resolution) - math.log(base_resolution)) / (num_levels - 1))
    return [int(math.floor(base_resolution * growth**level + 1e-6)) for level in range(num_levels)]


class DenseGridEncoding(nn.Module):
    """Multi-resolution dense grids, trilinear via `grid_sample` (align_corners: vertices at i / N)."""

    def __init__(self, resolutions: list[int], features_per_level: int, init_scale: float = 1e-4) -> None:
        super().__init__()
        self.resolutions = list(resolutions)
        self.features_per_level = features_per_level
        self.grids = nn.ParameterList(
            [
                nn.Parameter(torch.empty(1, features_per_level, n + 1, n + 1, n + 1).uniform_(-init_scale, init_scale))
                for n in self.resolutions
            ]
        )

    @property
    def output_dim(self) -> int:
        return len(self.resolutions) * self.features_per_level

    def forward(self, x01: torch.Tensor) -> torch.Tensor:
        coords = (x01.clamp(0.0, 1.0) * 2.0 - 1.0).view(1, -1, 1, 1, 3).to(self.grids[0].dtype)
        feats = [
            F.grid_sample(g, coords, mode="bilinear", padding_mode="border", align_corners=True).view(
                self.features_per_level, x01.shape[0]
            )
            for g in self.grids
        ]
        return torch.cat(feats, dim=0).t()

    def vertex_features(self, level: int, ijk: torch.Tensor) -> torch.Tensor:
        g = self.grids[level][0]  # [F, z, y, x]
        return g[:, ijk[..., 2], ijk[..., 1], ijk[..., 0]].movedim(0, -1)


class _HashedInterpolation(torch.autograd.Function):
    """Σ_corners w · table[idx] per feature, with a hand-written backward (index_add of w · grad).

    Layout [levels, 8, points] keeps every elementwise op contiguous; the table is [F, rows] so each
    feature is a 1-D gather. No gradient flows to the positions (the fields never need it).
    """

    @staticmethod
    def forward(ctx, table: torch.Tensor, idx: torch.Tensor, w: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        flat = idx.reshape(-1)
        out = torch.stack([(f.index_select(0, flat).view_as(w) * w).sum(dim=1) for f in table])  # [F, L, B]
        ctx.save_for_backward(idx, w)
        ctx.rows = table.shape[1]
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):  # type: ignore[override]
        idx, w = ctx.saved_tensors
        flat = idx.reshape(-1)
        grads = [
            torch.zeros(ctx.rows, dtype=w.dtype, device=w.device).index_add_(0, flat, (w * g[:, None, :]).reshape(-1))
            for g in grad
        ]
        return torch.stack(grads), None, None


class HashGridEncoding(nn.Module):
    """Instant-NGP multi-resolution hash encoding in plain PyTorch. Output [B, levels * features]."""

    def __init__(self, config: HashGridConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or HashGridConfig()
        self.table_size = 2**cfg.log2_table_size
        self.resolutions = level_resolutions(cfg.num_levels, cfg.base_resolution, cfg.max_resolution)
        dense = [n for n in self.resolutions if (n + 1) ** 3 <= self.table_size]
        self.hashed_resolutions = self.resolutions[len(dense) :]
        self.dense = DenseGridEncoding(dense, cfg.features_per_level, cfg.init_scale) if dense else None
        n_hashed = len(self.hashed_resolutions)
        # [F, levels * T]: one 1-D table per feature (fast gathers); level l owns rows [l T, (l+1) T).
        self.table = nn.Parameter(
            torch.empty(cfg.features_per_level, n_hashed * self.table_size).uniform_(-cfg.init_scale, cfg.init_scale)
        )
        self.register_buffer(
            "_hashed_res", torch.tensor(self.hashed_resolutions, dtype=torch.float32)[:, None, None], persistent=False
        )
        self.register_buffer("_primes", torch.tensor(HASH_PRIMES, dtype=torch.int64)[None, :, None], persistent=False)
        offsets = torch.arange(n_hashed, dtype=torch.int64)[:, None] * self.table_size
        self.register_buffer("_level_offsets", offsets, persistent=False)
        # int32 indices are faster; they hold while levels * T < 2^31.
        self.index_dtype = torch.int32 if n_hashed * self.table_size < 2**31 else torch.int64

    @property
    def output_dim(self) -> int:
        return self.config.num_levels * self.config.features_per_level

    @property
    def num_dense_levels(self) -> int:
        return 0 if self.dense is None else len(self.dense.resolutions)

    def forward(self, x01: torch.Tensor) -> torch.Tensor:
        x01 = x01.clamp(0.0, 1.0)
        parts = []
        if self.dense is not None:
            parts.append(self.dense(x01))
        if self.hashed_resolutions:
            parts.append(self._hashed(x01))
        return torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]

    @torch.no_grad()
    def corner_indices_and_weights(self, x01: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Table rows and trilinear weights of the 8 cell corners, each [hashed levels, 8, B]."""
        res = self._hashed_res
        scaled = x01.float().t().contiguous()[None] * res  # [L, 3, B]
        cell = torch.minimum(scaled.floor(), res - 1.0)  # x == 1 stays in the last cell
        frac = scaled - cell
        mask = self.table_size - 1
        # Only the low bits of i·p survive the mask, and they are those of i·(p mod T): with the primes reduced
        # the products stay below 2^31 (finest resolution × T < 2^31) and int32 is exact.
        primes = self._primes & mask
        if self.index_dtype == torch.int32 and self.hashed_resolutions[-1] * mask < 2**31:
            cell_i, primes = cell.to(torch.int32), primes.to(torch.int32)
        else:
            cell_i = cell.long()
        lo = (cell_i * primes) & mask
        hi = (lo + primes) & mask  # (i + 1) p = i p + p; only the low bits matter
        lo, hi = lo.to(self.index_dtype), hi.to(self.index_dtype)
        offsets = self._level_offsets.to(self.index_dtype)
        x0, y0, z0 = lo.unbind(1)
        x1, y1, z1 = hi.unbind(1)
        z0, z1 = z0 + offsets, z1 + offsets  # offsets are multiples of T: adding them commutes with xor
        xy = (x0 ^ y0, x0 ^ y1, x1 ^ y0, x1 ^ y1)
        idx = torch.stack([a ^ b for a in xy for b in (z0, z1)], dim=1)
        fx, fy, fz = frac.unbind(1)
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        wxy = (gx * gy, gx * fy, fx * gy, fx * fy)
        w = torch.stack([a * b for a in wxy for b in (gz, fz)], dim=1)
        return idx, w.to(self.table.dtype)

    def _hashed(self, x01: torch.Tensor) -> torch.Tensor:
        idx, w = self.corner_indices_and_weights(x01)
        out = _HashedInterpolation.apply(self.table, idx, w)  # [F, L, B]
        n_out = len(self.hashed_resolutions) * self.config.features_per_level
        return out.permute(2, 1, 0).reshape(x01.shape[0], n_out)

    def hashed_index(self, hashed_level: int, ijk: torch.Tensor) -> torch.Tensor:
        """Table row of integer vertex `ijk` ([..., 3]) on the given hashed level."""
        h = (ijk.long() * self._primes[0, :, 0]) & (self.table_size - 1)
        return (h[..., 0] ^ h[..., 1] ^ h[..., 2]) + hashed_level * self.table_size

    def vertex_features(self, level: int, ijk: torch.Tensor) -> torch.Tensor:
        """Stored feature of vertex `ijk` on `level` (0 = coarsest), for checks and debugging."""
        if level < self.num_dense_levels:
            assert self.dense is not None
            return self.dense.vertex_features(level, ijk)
        return self.table[:, self.hashed_index(level - self.num_dense_levels, ijk)].movedim(0, -1)


class SphericalHarmonics(nn.Module):
    """Real SH basis of view directions up to degree 4 (16 values), the Instant-NGP direction encoding."""

    def __init__(self, degree: int = 4) -> None:
        super().__init__()
        if not 1 <= degree <= 4:
            raise ValueError("SH degree must be 1..4")
        self.degree = degree

    @property
    def output_dim(self) -> int:
        return self.degree**2

    def forward(self, dirs: torch.Tensor) -> torch.Tensor:
        x, y, z = dirs.unbind(-1)
        out = [torch.full_like(x, 0.28209479177387814)]
        if self.degree > 1:
            out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
        if self.degree > 2:
            xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
            out += [
                1.0925484305920792 * xy,
                -1.0925484305920792 * yz,
                0.94617469575755997 * zz - 0.31539156525251999,
                -1.0925484305920792 * xz,
                0.54627421529603959 * (xx - yy),
            ]
        if self.degree > 3:
            out += [
                0.59004358992664352 * y * (-3.0 * xx + yy),
                2.8906114426405538 * xy * z,
                0.45704579946446572 * y * (1.0 - 5.0 * zz),
                0.3731763325901154 * z * (5.0 * zz - 3.0),
                0.45704579946446572 * x * (1.0 - 5.0 * zz),
                1.4453057213202769 * z * (xx - yy),
                0.59004358992664352 * x * (-xx + 3.0 * yy),
            ]
        return torch.stack(out, dim=-1)


class FourierEncoding(nn.Module):
    """NeRF positional encoding [x, sin(2^k x), cos(2^k x)] for k < num_frequencies."""

    def __init__(self, num_frequencies: int, include_input: bool = True) -> None:
        super().__init__()
        self.num_frequencies = num_frequencies
        self.include_input = include_input
        self.register_buffer("_freqs", 2.0 ** torch.arange(num_frequencies, dtype=torch.float32), persistent=False)

    def output_dim(self, input_dim: int = 3) -> int:
        return input_dim * (2 * self.num_frequencies + int(self.include_input))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scaled = (x[..., None] * self._freqs).flatten(-2)
        parts = [torch.sin(scaled), torch.cos(scaled)]
        if self.include_input:
            parts.insert(0, x)
        return torch.cat(parts, dim=-1)
