from __future__ import annotations

import math

import torch

from services.nerf.appearance import ssim
from services.nerf.losses import LossConfig, nerfw_loss, psnr
from services.nerf.occupancy import OccupancyConfig, OccupancyGrid, march_rays
from services.nerf.renderer import SampleWeights, composite, distortion_loss, exclusive_cumsum_per_ray


def _packed(counts: list[int]) -> torch.Tensor:
    return torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))


def test_exclusive_cumsum_per_ray() -> None:
    ridx = _packed([3, 0, 2])
    v = torch.tensor([1.0, 2.0, 3.0, 10.0, 20.0])
    assert exclusive_cumsum_per_ray(v, ridx, 3).tolist() == [0.0, 1.0, 3.0, 0.0, 10.0]


def test_composite_matches_nerfw_equations() -> None:
    torch.manual_seed(0)
    counts = [4, 0, 3]
    ridx = _packed(counts)
    s = len(ridx)
    sigma, sigma_t = torch.rand(s) * 3, torch.rand(s)
    rgb, rgb_t, beta = torch.rand(s, 3), torch.rand(s, 3), torch.rand(s)
    deltas = torch.full((s,), 0.3)
    t = torch.cat([torch.arange(c, dtype=torch.float32) * 0.3 + 0.15 for c in counts])
    bg = torch.tensor([0.2, 0.4, 0.6])
    out = composite(sigma, rgb, deltas, t, ridx, 3, bg, transient=(sigma_t, rgb_t, beta), beta_min=0.1)
    start = 0
    for r, c in enumerate(counts):
        sl = slice(start, start + c)
        start += c
        T, rgb_ref, beta_ref, acc, Ts, rgb_s, acc_s = 1.0, torch.zeros(3), 0.1, 0.0, 1.0, torch.zeros(3), 0.0
        for i in range(sl.start, sl.stop):
            a, at = 1 - math.exp(-sigma[i] * 0.3), 1 - math.exp(-sigma_t[i] * 0.3)
            rgb_ref += T * (a * rgb[i] + at * rgb_t[i])
            beta_ref += T * at * beta[i]
            acc += T * (a + at)
            T *= math.exp(-(sigma[i] + sigma_t[i]) * 0.3)
            rgb_s += Ts * a * rgb[i]
            acc_s += Ts * a
            Ts *= math.exp(-sigma[i] * 0.3)
        assert torch.allclose(out.rgb[r], rgb_ref + (1 - acc) * bg, atol=1e-5)
        assert torch.allclose(out.rgb_static[r], rgb_s + (1 - acc_s) * bg, atol=1e-5)
        assert abs(out.beta[r] - beta_ref) < 1e-5 and abs(out.accumulation[r] - acc) < 1e-5
    assert torch.allclose(out.rgb[1], bg)  # a ray without samples shows the background


def test_distortion_loss_matches_brute_force() -> None:
    torch.manual_seed(1)
    ridx = _packed([5, 3])
    w, t, d = torch.rand(8), torch.sort(torch.rand(8)).values, torch.rand(8) * 0.1
    t = torch.cat([torch.sort(t[:5]).values, torch.sort(t[5:]).values])
    got = distortion_loss(SampleWeights(w, t, d, ridx, 2))
    ref = 0.0
    for r in range(2):
        m = ridx == r
        wr, tr, dr = w[m], t[m], d[m]
        ref += (wr[:, None] * wr[None] * (tr[:, None] - tr[None]).abs()).sum() + (wr**2 * dr).sum() / 3
    assert torch.allclose(got, ref / 2, atol=1e-6)


def test_nerfw_loss_terms() -> None:
    ridx = _packed([2, 2])
    s = 4
    out = composite(
        torch.ones(s), torch.full((s, 3), 0.5), torch.full((s,), 0.5), torch.rand(s), ridx, 2, torch.zeros(3),
        transient=(torch.full((s,), 0.2), torch.rand(s, 3), torch.ones(s)), beta_min=0.1,
    )
    target = torch.rand(2, 3)
    terms = nerfw_loss(out, target, LossConfig(lambda_u=0.5))
    beta = out.beta[:, None]
    assert torch.allclose(terms.color, ((out.rgb - target) ** 2 / (2 * beta**2)).mean())
    assert torch.allclose(terms.beta, 3 + torch.log(out.beta).mean())
    assert torch.allclose(terms.transient, torch.tensor(0.5 * 0.2))
    assert torch.allclose(terms.total, terms.color + terms.beta + terms.transient)


def test_psnr_and_ssim() -> None:
    img = torch.rand(32, 32, 3)
    assert abs(ssim(img, img) - 1.0) < 1e-6
    noisy = (img + 0.1 * torch.randn_like(img)).clamp(0, 1)
    assert 0 < ssim(noisy, img) < 0.95
    assert abs(psnr(torch.full((4, 3), 0.5), torch.full((4, 3), 0.6)) - 20.0) < 1e-4


def test_occupancy_grid_skips_empty_space() -> None:
    step = 2 * math.sqrt(3) / 128
    grid = OccupancyGrid(OccupancyConfig(resolution=16, start_step=0, update_every=1), -torch.ones(3), torch.ones(3), step)
    assert grid.occupied_fraction() == 1.0

    def ball(x: torch.Tensor) -> torch.Tensor:  # dense inside a ball of radius 0.3
        return torch.where(x.norm(dim=-1) < 0.3, 100.0, 0.0)

    grid.update(0, ball, torch.Generator().manual_seed(0))
    assert 0.0 < grid.occupied_fraction() < 0.05
    o = torch.tensor([[-1.0, 0.0, 0.0], [-1.0, 0.9, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    near, far = torch.zeros(2), torch.full((2,), 2.0)
    dense = march_rays(o, d, near, far, step, None)
    sparse = march_rays(o, d, near, far, step, grid)
    assert dense.num_samples == 2 * 74
    assert 0 < sparse.num_samples < 0.5 * dense.num_samples
    assert (sparse.ray_indices == 0).all()  # the second ray passes far from the ball
    assert (sparse.positions.norm(dim=-1) < 0.3 + 2 * 2 / 16 * math.sqrt(3)).all()
    assert torch.equal(sparse.ray_indices, torch.sort(sparse.ray_indices).values)
