from __future__ import annotations

import math

import pytest
import torch
from skimage.metrics import structural_similarity
from tests.nerf.nerf_testkit import dataset_of, small_trainer_config

from services.nerf.appearance import AppearanceConfig, evaluate_heldout, ssim
from services.nerf.losses import psnr
from services.nerf.models import evaluating
from services.nerf.baseline import BaselineModelConfig
from services.nerf.export import render_views
from services.nerf.trainer import build_model, load_model, train
from shared.stage_context import SilentContext


def test_hash_model_forward_and_prepass_agree(scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names[:2], scene_box)
    cfg = small_trainer_config().model
    model = build_model(cfg, data.num_images, scene_box).eval()
    model.config.render_segment_steps = 0  # the training path, in eval mode
    rays = data.sample(300, torch.Generator().manual_seed(0))
    with torch.no_grad():
        model.config.density_prepass = "off"
        full = model(rays)
        model.config.density_prepass = "on"
        pruned = model(rays)
    assert full.rgb.shape == (300, 3) and full.depth.shape == (300,)
    assert pruned.num_samples <= full.num_samples
    assert torch.allclose(full.rgb, pruned.rgb, atol=2e-3)


@pytest.fixture(scope="module")
def trained_small(tmp_path_factory, scene, scene_box):
    data = dataset_of(scene, scene.train_names, scene_box)
    result = train(small_trainer_config(max_steps=200), data, SilentContext(), tmp_path_factory.mktemp("m") / "m.pt")
    model, _ = load_model(result.checkpoint_path, "cpu")
    return model, data


def test_segment_render_terminates_early_and_matches_the_training_path(trained_small, monkeypatch) -> None:
    """Static renders march a few steps at a time and drop opaque rays: the same image from fewer density
    evaluations."""
    model, data = trained_small
    rays = data.image_rays(0)
    app = model.mean_appearance()
    evaluated = []
    density = model.field.static.density
    monkeypatch.setattr(model.field.static, "density", lambda x: evaluated.append(len(x)) or density(x))

    def render(segment_steps: int):
        evaluated.clear()
        model.config.render_segment_steps = segment_steps
        with torch.no_grad(), evaluating(model):
            return model(rays, appearance=app), sum(evaluated)

    full, full_evals = render(0)
    segments, segment_evals = render(8)
    assert segment_evals < 0.6 * full_evals
    assert (segments.rgb - full.rgb).abs().max() < 0.02
    assert (segments.accumulation - full.accumulation).abs().max() < 0.02
    opaque = full.accumulation > 0.9
    assert torch.allclose(segments.depth[opaque], full.depth[opaque], rtol=0.02, atol=1e-3)


def test_baseline_trains_with_the_same_interface(tmp_path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    base = BaselineModelConfig(
        depth=2, width=32, skip_layer=1, num_coarse=8, num_fine=8, appearance_dim=4, train_background="black",
        transient_start_step=6,
    )
    cfg = small_trainer_config(model=base, max_steps=12, lr=5e-3, batch_rays=64, eval_interval=6)
    result = train(cfg, data, SilentContext(), tmp_path / "b.pt")
    assert result.steps == 12 and len(result.curve) == 3
    model, loaded = load_model(tmp_path / "b.pt", "cpu")
    assert loaded.model.kind == "nerfw-baseline"
    out = model(data.sample(10))
    assert out.rgb.shape == (10, 3) and out.beta is not None and "rgb_coarse" in out.extras


def reference_ssim(img: torch.Tensor, ref: torch.Tensor) -> float:
    """scikit-image's SSIM with the settings of Wang et al. 2004 (Gaussian window sigma 1.5, 11 taps)."""
    return float(structural_similarity(img.clamp(0, 1).numpy(), ref.numpy(), channel_axis=2, data_range=1.0,
                                       gaussian_weights=True, sigma=1.5, use_sample_covariance=False))


def smooth_image(seed: int, h: int = 40, w: int = 48) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(1, 3, h // 8, w // 8, generator=g)
    return torch.nn.functional.interpolate(coarse, (h, w), mode="bilinear", align_corners=False)[0].permute(1, 2, 0)


def test_psnr_of_known_errors() -> None:
    target = 0.1 + 0.8 * smooth_image(0)  # in [0.1, 0.9]: no clamping below
    assert psnr(target + 0.1, target) == pytest.approx(20.0, abs=1e-4)  # MSE 0.01
    assert psnr(target - 0.01, target) == pytest.approx(40.0, abs=1e-3)  # MSE 1e-4
    assert psnr(target, target) == pytest.approx(100.0)  # floored at MSE 1e-10
    over = target.clone()
    over[0, 0] = 5.0  # a prediction above 1 is clamped: the error there is 1 - target
    expected = -10 * math.log10(float((1.0 - target[0, 0]).square().sum()) / target.numel())
    assert psnr(over, target) == pytest.approx(expected, abs=1e-4)


def test_ssim_matches_the_reference_implementation() -> None:
    img = smooth_image(1)
    assert ssim(img, img) == pytest.approx(1.0, abs=1e-6)
    noisy = (img + 0.1 * torch.randn(img.shape, generator=torch.Generator().manual_seed(2))).clamp(0, 1)
    shifted = torch.roll(img, 3, dims=1)
    for other in (noisy, shifted, 1.0 - img, smooth_image(3)):
        assert ssim(other, img) == pytest.approx(reference_ssim(other, img), abs=1e-5)
    assert ssim(noisy, img) < 0.9 and ssim(1.0 - img, img) < 0.0
    with pytest.raises(ValueError):
        ssim(img[:8], img[:8])


def test_appearance_protocol_only_moves_the_embedding(tmp_path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    held = dataset_of(scene, scene.heldout_names, scene_box)
    train(small_trainer_config(max_steps=40), data, SilentContext(), tmp_path / "c.pt")
    model, _ = load_model(tmp_path / "c.pt", "cpu")
    before = {k: v.clone() for k, v in model.state_dict().items()}

    # No optimisation: the score is that of the right half of a static render with the mean appearance,
    # PSNR over the pixels without people, SSIM over the whole half
    unchanged = evaluate_heldout(model, held, AppearanceConfig(steps=0, score_initial=True))
    assert [r.name for r in unchanged] == held.names
    for i, r in enumerate(unchanged):
        h, w = held.sizes[i]
        with torch.no_grad(), evaluating(model):
            out = model(held.image_rays(i), appearance=model.mean_appearance(), with_transient=False)
        pred, gt = out.rgb_static.view(h, w, 3)[:, w // 2:], held.image(i)[:, w // 2:]
        keep = held.valid_mask(i)[:, w // 2:]
        assert r.psnr == pytest.approx(psnr(pred[keep], gt[keep]), abs=1e-3)
        assert r.psnr_no_optimisation == pytest.approx(r.psnr, abs=1e-6)
        assert r.ssim == pytest.approx(reference_ssim(pred, gt), abs=1e-4)

    results = evaluate_heldout(model, held, AppearanceConfig(steps=5, batch_rays=256, score_initial=True))
    assert [r.psnr_no_optimisation for r in results] == pytest.approx([r.psnr for r in unchanged], abs=1e-6)
    assert any(abs(r.psnr - r.psnr_no_optimisation) > 1e-4 for r in results)  # the embedding moved
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())  # nothing else did
    written = render_views(model, held, tmp_path / "views")
    assert len(written) == 4 and all(p.exists() for p in written)


def test_appearance_fit_marches_each_ray_once(trained_small, scene, scene_box, monkeypatch) -> None:
    """The protocol's fit shades the same marched samples at every step: more steps cost no more density
    evaluations, and the baseline's static samples shade to its own static render."""
    model, _ = trained_small
    held = dataset_of(scene, scene.heldout_names[:1], scene_box)
    evaluated = []
    density = model.field.static.density
    monkeypatch.setattr(model.field.static, "density", lambda x: evaluated.append(len(x)) or density(x))
    counts = []
    for steps in (2, 20):
        evaluated.clear()
        evaluate_heldout(model, held, AppearanceConfig(steps=steps, batch_rays=128, fit_rays=512))
        counts.append(sum(evaluated))
    assert counts[0] == counts[1] > 0

    base = build_model(BaselineModelConfig(depth=2, width=16, skip_layer=1, num_coarse=8, num_fine=8,
                                           appearance_dim=4), held.num_images, scene_box).eval()
    rays = held.image_rays(0)
    with torch.no_grad():
        direct = base(rays, appearance=base.mean_appearance(), with_transient=False)
        shaded = base.shade(base.static_samples(rays), rays.image_idx, base.mean_appearance())
    assert torch.allclose(direct.rgb_static, shaded.rgb_static, atol=1e-5)
    assert torch.allclose(direct.depth, shaded.depth, atol=1e-4)
