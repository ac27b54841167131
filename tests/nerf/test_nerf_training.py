from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tests.nerf.nerf_testkit import dataset_of, small_trainer_config

from services.nerf.losses import psnr
from services.nerf.renderer import render_chunked
from services.nerf.trainer import load_model, train
from shared.errors import Cancelled
from shared.stage_context import SilentContext


def _heldout_psnr(model, data) -> float:
    scores = []
    for i in range(data.num_images):
        rays = data.image_rays(i)
        out = render_chunked(lambda sl: model(rays.slice(sl), appearance=model.mean_appearance()), len(rays), 4096)
        scores.append(psnr(out.rgb_static, data.image(i).reshape(-1, 3)))
    return float(np.mean(scores))


def _mean_colour_psnr(train_data, held_data) -> float:
    mean = torch.cat([train_data.image(i).reshape(-1, 3) for i in range(train_data.num_images)]).mean(0)
    return float(np.mean([psnr(mean.expand(h * w, 3), held_data.image(i).reshape(-1, 3)) for i, (h, w) in enumerate(held_data.sizes)]))


def test_training_learns_the_scene(tmp_path: Path, scene, scene_box) -> None:
    train_data = dataset_of(scene, scene.train_names, scene_box)
    held = dataset_of(scene, scene.heldout_names, scene_box)
    ctx = SilentContext()
    result = train(small_trainer_config(max_steps=300, eval_interval=50), train_data, ctx, tmp_path / "ckpt.pt")
    assert result.steps == 300
    assert result.checkpoint_path.exists() and (tmp_path / "scene_box.json").exists()
    loss = {p.step: p.loss for p in result.curve}  # mean loss of the steps since the previous point
    assert loss[100] < 0.8 * loss[50], loss  # static phase: plain MSE
    assert loss[300] < loss[200], loss  # NeRF-W phase (transient on from step 100): β-weighted loss
    assert result.curve[-1].psnr > result.curve[0].psnr + 5.0
    assert all(b.time_s >= a.time_s for a, b in zip(result.curve, result.curve[1:]))
    assert any("psnr" in m and "loss" in m for _, m in ctx.events)
    model, _ = load_model(result.checkpoint_path, "cpu")
    ours, baseline = _heldout_psnr(model, held), _mean_colour_psnr(train_data, held)
    print(f"held-out PSNR {ours:.2f} dB vs mean colour {baseline:.2f} dB; curve {[(p.step, round(p.psnr, 2)) for p in result.curve]}")
    assert ours >= baseline + 3.0, (ours, baseline)


def test_resume_continues_steps_and_keeps_the_model(tmp_path: Path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    ckpt = tmp_path / "ckpt.pt"
    first = train(small_trainer_config(max_steps=30, checkpoint_interval=10), data, SilentContext(), ckpt)
    saved = torch.load(ckpt, weights_only=False)
    assert saved["step"] == 30 and "grid.occupied" in saved["model"] and saved["scene_box"] == scene_box.model_dump()
    model_before, _ = load_model(ckpt, "cpu")
    ctx = SilentContext()
    second = train(small_trainer_config(max_steps=40), data, ctx, ckpt)
    assert second.resumed_from_step == 30 and second.steps == 40
    assert any("resumed at step 30" in m for _, m in ctx.events)
    assert [p.step for p in second.curve[: len(first.curve)]] == [p.step for p in first.curve]
    # The resumed model started from the checkpoint: ten more steps move it a little, not back to init.
    model_after, _ = load_model(ckpt, "cpu")
    before = model_before.field.static.encoding.table
    after = model_after.field.static.encoding.table
    fresh_init_scale = 1e-4
    assert (after - before).abs().mean() < before.abs().mean()
    assert before.abs().mean() > 10 * fresh_init_scale
    # Resuming a finished run does no work.
    again = train(small_trainer_config(max_steps=40), data, SilentContext(), ckpt)
    assert again.steps == 40 and again.resumed_from_step == 40


class CancelAfter(SilentContext):
    def __init__(self, calls: int) -> None:
        super().__init__()
        self.calls = calls
        self.asked = 0

    def cancelled(self) -> bool:
        self.asked += 1
        return self.asked > self.calls


def test_cancel_raises_between_steps_and_leaves_a_checkpoint(tmp_path: Path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    ckpt = tmp_path / "ckpt.pt"
    with pytest.raises(Cancelled):
        train(small_trainer_config(max_steps=1000, checkpoint_interval=1000), data, CancelAfter(7), ckpt)
    assert ckpt.exists()
    assert torch.load(ckpt, weights_only=False)["step"] == 7
    resumed = train(small_trainer_config(max_steps=9), data, SilentContext(), ckpt)
    assert resumed.resumed_from_step == 7 and resumed.steps == 9


def test_time_cap_stops_training_and_says_so(tmp_path: Path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    ctx = SilentContext()
    result = train(small_trainer_config(max_steps=10**6, time_budget_s=1.0), data, ctx, tmp_path / "c.pt")
    assert result.stopped_by == "time_budget"
    assert 1.0 <= result.wall_time_s < 3.0
    assert len(ctx.warnings) == 1
    assert f"step {result.steps} of 1000000" in ctx.warnings[0] and f"{result.final_psnr:.2f} dB" in ctx.warnings[0]


def test_a_slow_machine_trains_the_same_model(tmp_path: Path, scene, scene_box, monkeypatch) -> None:
    """The budget is steps: a machine whose every step takes 50x longer (a clock running 50x fast) ends at the
    same steps with the same weights, only later; the time cap is far enough not to cut it."""
    data = dataset_of(scene, scene.train_names, scene_box)
    config = small_trainer_config(max_steps=30, time_budget_s=10**4, eval_interval=10)
    quiet = train(config, data, SilentContext(), tmp_path / "quiet.pt")
    real = time.perf_counter
    monkeypatch.setattr("services.nerf.trainer.time.perf_counter", lambda: 50.0 * real())
    busy_ctx = SilentContext()
    busy = train(config, data, busy_ctx, tmp_path / "busy.pt")
    assert busy.steps == quiet.steps == 30 and busy.stopped_by == "max_steps" and not busy_ctx.warnings
    assert busy.wall_time_s > 10 * quiet.wall_time_s
    a, b = (torch.load(r.checkpoint_path, weights_only=False)["model"] for r in (quiet, busy))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_a_plateau_ends_training_before_the_target(tmp_path: Path, scene, scene_box) -> None:
    data = dataset_of(scene, scene.train_names, scene_box)
    config = small_trainer_config(max_steps=10**5, eval_interval=10, plateau_db=50.0, plateau_points=2)
    result = train(config, data, SilentContext(), tmp_path / "p.pt")
    assert result.stopped_by == "plateau" and result.steps == 20  # no 50 dB gain: stops at the first chance
