from __future__ import annotations

import torch
from tests.nerf.nerf_testkit import dataset_of, small_trainer_config

from services.nerf.appearance import AppearanceConfig, evaluate_heldout
from services.nerf.baseline import BaselineModelConfig
from services.nerf.export import render_views
from services.nerf.trainer import build_model, load_model, train
from shared.stage_context import SilentContext


def test_hash_model_forward_and_prepass_agree(scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names[:2], scene_box)
    cfg = small_trainer_config().model
    model = build_model(cfg, data.num_images, scene_box).eval()
    rays = data.sample(300, torch.Generator().manual_seed(0))
    with torch.no_grad():
        model.config.density_prepass = "off"
        full = model(rays)
        model.config.density_prepass = "on"
        pruned = model(rays)
    assert full.rgb.shape == (300, 3) and full.depth.shape == (300,)
    assert pruned.num_samples <= full.num_samples
    assert torch.allclose(full.rgb, pruned.rgb, atol=2e-3)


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


def test_appearance_protocol_only_moves_the_embedding(tmp_path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    held = dataset_of(scene, scene.heldout_names, scene_box)
    train(small_trainer_config(max_steps=40), data, SilentContext(), tmp_path / "c.pt")
    model, _ = load_model(tmp_path / "c.pt", "cpu")
    before = {k: v.clone() for k, v in model.state_dict().items()}
    results = evaluate_heldout(model, held, AppearanceConfig(steps=5, batch_rays=256, score_initial=True))
    assert [r.name for r in results] == held.names
    assert all(0 < r.psnr < 60 and -1 <= r.ssim <= 1 and r.psnr_no_optimisation is not None for r in results)
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    written = render_views(model, held, tmp_path / "views")
    assert len(written) == 4 and all(p.exists() for p in written)
