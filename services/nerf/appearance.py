"""NeRF-W test-time appearance protocol and image metrics (PSNR, Gaussian-window SSIM).

For a held-out image only a fresh appearance embedding is optimised, on the left half of the
image; PSNR and SSIM are scored on the right half, rendered static-only with that embedding. The model's
weights are frozen, so each ray is marched once (`NerfModel.static_samples`) and only shaded again
(`NerfModel.shade`) as the embedding moves.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from services.nerf.config import AppearanceConfig
from services.nerf.data import RayBundle, RayDataset
from services.nerf.losses import psnr
from services.nerf.models import NerfModel, evaluating
from services.nerf.renderer import StaticSamples


@dataclass
class AppearanceResult:
    name: str
    psnr: float  # right half
    ssim: float  # right half
    psnr_no_optimisation: float | None  # right half with the initial embedding (if score_initial)


def gaussian_window(size: int = 11, sigma: float = 1.5, device: torch.device | None = None) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float32, device=device) - (size - 1) / 2.0
    g = torch.exp(-(x**2) / (2.0 * sigma**2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim(img: torch.Tensor, ref: torch.Tensor, window: int = 11, sigma: float = 1.5) -> float:
    """Mean SSIM (Wang et al. 2004) of [H, W, 3] images in [0, 1], Gaussian window, valid region only."""
    c1, c2 = 0.01**2, 0.03**2
    x = img.clamp(0.0, 1.0).permute(2, 0, 1)[:, None].float()  # [3, 1, H, W]
    y = ref.permute(2, 0, 1)[:, None].float()
    w = gaussian_window(window, sigma, x.device)[None, None]
    if x.shape[-1] < window or x.shape[-2] < window:
        raise ValueError(f"image {tuple(img.shape[:2])} smaller than the SSIM window {window}")
    mu_x, mu_y = F.conv2d(x, w), F.conv2d(y, w)
    sxx = F.conv2d(x * x, w) - mu_x**2
    syy = F.conv2d(y * y, w) - mu_y**2
    sxy = F.conv2d(x * y, w) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sxy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2)
    return float((num / den).mean().item())


@torch.no_grad()
def static_samples_chunked(model: NerfModel, rays: RayBundle, chunk: int) -> StaticSamples:
    """`model.static_samples` of many rays, `chunk` rays at a time."""
    return StaticSamples.cat([model.static_samples(rays.slice(slice(s, s + chunk))) for s in range(0, len(rays), chunk)])


@torch.no_grad()
def render_appearances(model: NerfModel, rays: RayBundle, appearances: list[torch.Tensor | None], chunk: int
                       ) -> list[torch.Tensor]:
    """Static colours [R, 3] of `rays` with each of `appearances`: one marching and density pass for them all."""
    outs: list[list[torch.Tensor]] = [[] for _ in appearances]
    for s in range(0, len(rays), chunk):
        sub = rays.slice(slice(s, s + chunk))
        samples = model.static_samples(sub)
        for out, app in zip(outs, appearances):
            out.append(model.shade(samples, sub.image_idx, app).rgb_static)
    return [torch.cat(o) for o in outs]


def optimise_appearance(
    model: NerfModel, data: RayDataset, index: int, cols: slice, config: AppearanceConfig
) -> torch.Tensor | None:
    """A new embedding for image `index`, fitted on the pixels in `cols` (model weights frozen; eval mode).

    The weights are frozen, so where a ray samples and how much each sample counts do not change while the
    embedding does: `fit_rays` pixels are marched once, and every step only shades a batch of them again."""
    emb = model.appearance_embedding()
    if emb is None:
        return None
    init = model.mean_appearance() if config.init == "mean" else torch.zeros(emb.weight.shape[1])
    assert init is not None
    app = init.clone().to(emb.weight.device).requires_grad_(True)
    if config.steps == 0:
        return app.detach()
    h, w = data.sizes[index]
    col_ids = torch.arange(w, device=data.device)[cols]
    flat = (torch.arange(h, device=data.device)[:, None] * w + col_ids[None]).reshape(-1)
    valid = data.valid_mask(index).reshape(-1)[flat]
    flat = flat[valid] if bool(valid.any()) else flat
    gen = torch.Generator().manual_seed(config.seed + index)
    pool = flat[torch.randperm(len(flat), generator=gen)[: config.fit_rays].to(flat.device)]
    rays = data.rays_at(pool + data.image_start[index])
    assert rays.rgb is not None
    samples = static_samples_chunked(model, rays, config.chunk_rays)
    batch = min(config.batch_rays, len(pool))
    opt = torch.optim.Adam([app], lr=config.lr)
    params = [p for p in model.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        for _ in range(config.steps):
            pick = torch.randperm(len(pool), generator=gen)[:batch].to(pool.device)
            out = model.shade(samples.select_rays(pick), rays.image_idx[pick], app)
            loss = (out.rgb_static - rays.rgb[pick]).square().mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    finally:
        for p, f in zip(params, flags):
            p.requires_grad_(f)
    return app.detach()


def evaluate_heldout(
    model: NerfModel, data: RayDataset, config: AppearanceConfig | None = None
) -> list[AppearanceResult]:
    """The NeRF-W protocol on every image of `data` (images the model was not trained on)."""
    cfg = config or AppearanceConfig()
    results = []
    with evaluating(model):
        for i, name in enumerate(data.names):
            h, w = data.sizes[i]
            left, right = slice(0, w // 2), slice(w // 2, w)
            gt = data.image(i)[:, right]
            keep = data.valid_mask(i)[:, right]  # PSNR ignores person pixels; SSIM needs the full half
            app = optimise_appearance(model, data, i, left, cfg)
            init = model.mean_appearance() if cfg.init == "mean" else None
            apps = [app, init] if cfg.score_initial else [app]
            renders = [rgb.view(h, -1, 3) for rgb in render_appearances(model, data.image_rays(i, right), apps,
                                                                         cfg.chunk_rays)]
            pred = renders[0]
            before = psnr(renders[1][keep], gt[keep]) if cfg.score_initial else None
            results.append(AppearanceResult(name, psnr(pred[keep], gt[keep]), ssim(pred, gt), before))
    return results
