from __future__ import annotations

import pytest
import torch

from services.nerf.encodings import (
    DenseGridEncoding,
    FourierEncoding,
    HashGridConfig,
    HashGridEncoding,
    SphericalHarmonics,
    _HashedInterpolation,
    level_resolutions,
)

SMALL = HashGridConfig(num_levels=6, log2_table_size=12, base_resolution=4, max_resolution=64, init_scale=1.0)


def test_levels_split_into_dense_and_hashed() -> None:
    enc = HashGridEncoding(SMALL)
    assert enc.resolutions == level_resolutions(6, 4, 64)
    assert enc.resolutions[0] == 4 and enc.resolutions[-1] == 64
    assert 0 < enc.num_dense_levels < 6  # both code paths are exercised below
    assert all((n + 1) ** 3 <= 2**12 for n in enc.resolutions[: enc.num_dense_levels])
    assert enc(torch.rand(17, 3)).shape == (17, 12)
    assert enc(torch.rand(0, 3)).shape == (0, 12)


@pytest.mark.parametrize("level", range(6))
def test_interpolation_is_exact_at_grid_vertices(level: int) -> None:
    enc = HashGridEncoding(SMALL)
    n = enc.resolutions[level]
    ijk = torch.randint(0, n + 1, (64, 3))
    ijk[0] = torch.tensor([n, n, n])  # the far corner (x == 1) too
    out = enc(ijk.float() / n)[:, level * 2 : (level + 1) * 2]
    assert torch.allclose(out, enc.vertex_features(level, ijk), atol=1e-5)


@pytest.mark.parametrize("level", [0, 5])
def test_interpolation_is_trilinear_inside_a_cell(level: int) -> None:
    enc = HashGridEncoding(SMALL)
    n = enc.resolutions[level]
    base = torch.tensor([[1, 2, 0]])
    f = torch.tensor([[0.25, 0.5, 0.75]])
    out = enc((base + f) / n)[:, level * 2 : (level + 1) * 2]
    expected = torch.zeros(1, 2)
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                d = torch.tensor([[dx, dy, dz]])
                w = torch.where(d == 1, f, 1 - f).prod(dim=-1, keepdim=True)
                expected += w * enc.vertex_features(level, base + d)
    assert torch.allclose(out, expected, atol=1e-5)


def test_hash_encoding_is_differentiable() -> None:
    enc = HashGridEncoding(SMALL)
    x = torch.rand(200, 3)
    loss = enc(x).square().sum()
    loss.backward()
    assert enc.table.grad is not None and enc.table.grad.abs().sum() > 0
    assert enc.dense is not None and all(g.grad is not None and g.grad.abs().sum() > 0 for g in enc.dense.grids)
    # hand-written backward of the hashed gather against finite differences (float64)
    table = torch.randn(2, 64, dtype=torch.float64, requires_grad=True)
    idx = torch.randint(0, 64, (2, 8, 5), dtype=torch.int32)
    w = torch.rand(2, 8, 5, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda t: _HashedInterpolation.apply(t, idx, w), (table,))


def test_dense_grid_matches_vertices() -> None:
    enc = DenseGridEncoding([3, 7], features_per_level=4, init_scale=1.0)
    ijk = torch.randint(0, 8, (20, 3))
    out = enc(ijk.float() / 7)[:, 4:]
    assert torch.allclose(out, enc.vertex_features(1, ijk), atol=1e-5)


def test_direction_and_fourier_encodings() -> None:
    d = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    sh = SphericalHarmonics(4)(d)
    assert sh.shape == (10, 16) and torch.allclose(sh[:, 0], torch.full((10,), 0.28209479177387814))
    pe = FourierEncoding(3)
    assert pe(torch.zeros(4, 3)).shape == (4, pe.output_dim(3))
