"""NeRF-W test-time appearance protocol and image metrics (PSNR, Gaussian-window SSIM).

For a held-out image only a fresh appearance embedding is optimised, on the left half of the
image; PSNR and SSIM are scored on the right half, rendered static-only with that embedding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from services.nerf.config import AppearanceConfig
from services.nerf.data import RayDataset
from services.nerf.losses import psnr
from services.nerf.models import NerfModel, evaluating
from services.nerf.renderer import render_chunked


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


def _render_half(model: NerfModel, data: RayDataset, index: int, cols: slice, app: torch.Tensor | None, chunk: int) -> torch.Tensor:
    rays = data.image_rays(index, cols)
    out = render_chunked(lambda sl: model(rays.slice(sl), appearance=app, with_transient=False), len(rays), chunk)
    h = data.sizes[index][0]
    return out.rgb_static.view(h, -1, 3)


def optimise_appearance(
    model: NerfModel, data: RayDataset, index: int, cols: slice, config: AppearanceConfig
) -> torch.Tensor | None:
    """A new embedding for image `index`, fitted on the pixels in `cols` (model weights frozen)."""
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
    opt = torch.optim.Adam([app], lr=config.lr)
    gen = torch.Generator().manual_seed(config.seed + index)
    params = [p for p in model.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        for _ in range(config.steps):
            pick = flat[torch.randint(len(flat), (config.batch_rays,), generator=gen).to(flat.device)]
            rays = data.rays_at(pick + data.image_start[index])
            out = model(rays, appearance=app, with_transient=False)
            loss = (out.rgb_static - rays.rgb).square().mean()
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
            before = None
            if cfg.score_initial:
                init = model.mean_appearance() if cfg.init == "mean" else None
                before = psnr(_render_half(model, data, i, right, init, cfg.chunk_rays)[keep], gt[keep])
            app = optimise_appearance(model, data, i, left, cfg)
            pred = _render_half(model, data, i, right, app, cfg.chunk_rays)
            results.append(AppearanceResult(name, psnr(pred[keep], gt[keep]), ssim(pred, gt), before))
    return results
