"""Training loop shared by the hash-grid NeRF-W and the baseline: budget, progress, cancel, checkpoints, resume."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch

from services.nerf.baseline import NerfWBaseline
from services.nerf.config import BaselineModelConfig, HashModelConfig, TrainerConfig
from services.nerf.data import DepthRays, RayBundle, RayDataset
from services.nerf.losses import mse_to_psnr, nerfw_loss, sparse_depth_loss
from services.nerf.models import NerfModel, NerfWHashModel, evaluating
from services.nerf.renderer import render_chunked
from services.nerf.threads import ThreadGovernor, torch_threads
from shared.contracts.scene import SceneBox, TrainingCurvePoint
from shared.errors import InputError
from shared.stage_context import StageContext, raise_if_cancelled

CHECKPOINT_VERSION = 1


@dataclass
class TrainResult:
    steps: int
    wall_time_s: float  # training seconds (over all resumed runs)
    final_loss: float
    final_psnr: float
    curve: list[TrainingCurvePoint]
    checkpoint_path: Path
    resumed_from_step: int = 0
    stopped_by: str = "max_steps"  # "max_steps", "plateau" or "time_budget" (the cap cut training short)
    extras: dict = field(default_factory=dict)


# A curve metric: model -> PSNR (the benchmark passes a held-out evaluation; default: fixed train rays).
EvalFn = Callable[[NerfModel], float]


def resolve_device(kind: str) -> torch.device:
    if kind == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if kind == "cuda" and not torch.cuda.is_available():
        raise InputError("device 'cuda' asked for, but CUDA is not available")
    return torch.device(kind)


def build_model(config: HashModelConfig | BaselineModelConfig, num_images: int, scene_box: SceneBox) -> NerfModel:
    if isinstance(config, HashModelConfig):
        return NerfWHashModel(config, num_images, scene_box)
    return NerfWBaseline(config, num_images, scene_box)


def make_optimizer(model: NerfModel, lr: float) -> torch.optim.Optimizer:
    groups = model.param_groups(lr)
    for g in groups:
        g["base_lr"] = g["lr"]
    kwargs: dict = {"betas": (0.9, 0.99), "eps": 1e-15}
    try:
        return torch.optim.Adam(groups, fused=True, **kwargs)
    except (RuntimeError, TypeError):  # fused Adam unsupported for this device / dtype
        return torch.optim.Adam(groups, **kwargs)


def _set_lr(opt: torch.optim.Optimizer, config: TrainerConfig, step: int) -> None:
    # Over steps only: a schedule over seconds would make a busy machine decay the rate after fewer steps.
    factor = config.lr_final_ratio ** min(step / config.max_steps, 1.0)
    if config.warmup_steps > 0:
        factor *= min(1.0, (step + 1) / config.warmup_steps)
    for g in opt.param_groups:
        g["lr"] = g["base_lr"] * factor


@torch.no_grad()
def eval_psnr_on_rays(model: NerfModel, rays: RayBundle, chunk: int = 8192,
                      appearance: torch.Tensor | None = None) -> float:
    """Static-colour PSNR on `rays`, each with its image's appearance or the given one (e.g. the mean)."""
    with evaluating(model):
        out = render_chunked(lambda sl: model(rays.slice(sl), appearance=appearance, with_transient=False),
                             len(rays), chunk)
    assert rays.rgb is not None
    return mse_to_psnr(float((out.rgb_static.clamp(0, 1) - rays.rgb).square().mean().item()))


def save_checkpoint(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    box = payload.get("scene_box")
    if box is not None:
        SceneBox(**box).save(path.with_name("scene_box.json"))


@dataclass
class LoadedModel:
    model: NerfModel  # eval mode
    config: TrainerConfig
    image_names: list[str]  # image_names[i] is the image of appearance embedding i
    step: int


def load_checkpoint(checkpoint_path: Path, device: str = "auto") -> LoadedModel:
    """Model, trainer config and the trained images' names from a checkpoint written by `train`."""
    ckpt = torch.load(checkpoint_path, map_location="cpu", weights_only=False)
    config = TrainerConfig.model_validate(ckpt["config"])
    names = list(ckpt["image_names"])
    model = build_model(config.model, len(names), SceneBox(**ckpt["scene_box"]))
    model.load_state_dict(ckpt["model"])
    return LoadedModel(model.to(resolve_device(device)).eval(), config, names, int(ckpt.get("step", 0)))


def load_model(checkpoint_path: Path, device: str = "auto") -> tuple[NerfModel, TrainerConfig]:
    """Model (eval mode) and trainer config from a checkpoint written by `train`."""
    loaded = load_checkpoint(checkpoint_path, device)
    return loaded.model, loaded.config


@contextmanager
def flush_denormals(enabled: bool) -> Iterator[None]:
    """Flush denormal floats to zero while training only: the flag is process-wide, and left on it breaks
    other native libraries in the same process (MediaPipe's XNNPack delegate fails to prepare)."""
    if not enabled:
        yield
        return
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.set_flush_denormal(False)


def train(
    config: TrainerConfig,
    dataset: RayDataset,
    ctx: StageContext,
    checkpoint_path: Path,
    eval_fn: EvalFn | None = None,
    depth_rays: DepthRays | None = None,
) -> TrainResult:
    """Train (or resume from `checkpoint_path`) to max_steps or a plateau, within the time cap; checkpoint on the
    way. A run the cap cuts short is a job warning, with the steps reached and the PSNR measured. `depth_rays`
    (through SfM points) add the sparse depth loss where `config.loss` weights it."""
    with flush_denormals(config.flush_denormal), \
            torch_threads(config.threads, config.max_threads, config.threads_check_s, ctx.warn) as governor:
        result = _train(config, dataset, ctx, Path(checkpoint_path), eval_fn, governor, depth_rays)
    if result.stopped_by == "time_budget":
        ctx.warn(f"NeRF training hit its time cap of {config.time_budget_s:.0f} s at step {result.steps} of "
                 f"{config.max_steps} ({100 * result.steps / config.max_steps:.0f} %), PSNR {result.final_psnr:.2f} dB "
                 "(training-ray metric): the set is less trained than asked, the worker was slow or busy; raise "
                 "nerf.trainer.time_budget_s, or run again to resume from the checkpoint")
    return result


def plateaued(curve: list[TrainingCurvePoint], gain_db: float | None, points: int) -> bool:
    """The last curve point beat the best of the `points` before it by less than `gain_db`."""
    if gain_db is None or len(curve) <= points:
        return False
    return curve[-1].psnr - max(p.psnr for p in curve[-points - 1:-1]) < gain_db


def _train(config: TrainerConfig, dataset: RayDataset, ctx: StageContext, checkpoint_path: Path,
           eval_fn: EvalFn | None, governor: ThreadGovernor | None = None,
           depth_rays: DepthRays | None = None) -> TrainResult:
    device = resolve_device(config.device)
    dataset.to(device)
    if depth_rays is not None and (len(depth_rays) == 0 or not config.uses_sparse_depth):
        depth_rays = None
    if depth_rays is not None:
        depth_rays = depth_rays.to(device)
    with torch.random.fork_rng(devices=[]):  # the same seed, the same initial weights; the caller's RNG untouched
        torch.manual_seed(config.seed)
        model = build_model(config.model, dataset.num_images, dataset.scene_box).to(device)
    opt = make_optimizer(model, config.lr)
    step, elapsed, curve = 0, 0.0, []
    if checkpoint_path.exists():
        step, elapsed, curve = _resume(checkpoint_path, model, opt, dataset)
        ctx.progress(_fraction(config, step, elapsed), f"resumed at step {step}")
    start_step = step
    gen = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
    metric = eval_fn or _train_rays_metric(dataset, config)

    def payload() -> dict:
        return {
            "version": CHECKPOINT_VERSION,
            "config": config.model_dump(),
            "model": model.state_dict(),
            "optimizer": opt.state_dict(),
            "step": step,
            "elapsed_s": elapsed,
            "curve": [p.model_dump() for p in curve],
            "scene_box": dataset.scene_box.model_dump(),
            "image_names": dataset.names,
        }

    loss_window: list[float] = []

    def record() -> None:
        loss = sum(loss_window) / len(loss_window) if loss_window else None
        loss_window.clear()
        curve.append(TrainingCurvePoint(step=step, time_s=elapsed, psnr=metric(model), loss=loss))

    model.train()
    loss_value, last_eval_t, stopped_by = float("nan"), elapsed, "max_steps"
    pending_at = sorted(t for t in config.eval_at_s if t > elapsed)
    if step == 0:
        record()
    while step < config.max_steps:
        if config.time_budget_s is not None and elapsed >= config.time_budget_s:
            stopped_by = "time_budget"
            break
        if ctx.cancelled():
            save_checkpoint(checkpoint_path, payload())
            raise_if_cancelled(ctx)
        if governor is not None:
            governor.check()
        t0 = time.perf_counter()
        _set_lr(opt, config, step)
        model.on_train_step(step, gen)
        batch = dataset.sample(config.batch_rays, gen)
        out = model(batch, perturb=True, generator=gen)
        assert batch.rgb is not None
        terms = nerfw_loss(out, batch.rgb, config.loss)
        total = terms.total
        depth_term = None if depth_rays is None else _depth_term(model, depth_rays, config, gen)
        if depth_term is not None:
            total = total + depth_term
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        step += 1
        if device.type == "cuda":
            torch.cuda.synchronize()
        elapsed += time.perf_counter() - t0
        loss_value = float(total.item())
        loss_window.append(loss_value)
        if step % config.log_interval == 0:
            ctx.progress(
                _fraction(config, step, elapsed),
                f"step {step}/{config.max_steps} loss {loss_value:.4f} psnr {mse_to_psnr(terms.mse_static):.2f}"
                f" samples/ray {out.num_samples / max(1, len(batch)):.1f}"
                + ("" if depth_term is None else f" depth {float(depth_term.item()):.4f}"),
            )
        due_time = config.eval_every_s is not None and elapsed - last_eval_t >= config.eval_every_s
        while pending_at and elapsed >= pending_at[0]:
            pending_at.pop(0)
            due_time = True
        if step % config.eval_interval == 0 or due_time:
            record()
            last_eval_t = elapsed
            if plateaued(curve, config.plateau_db, config.plateau_points):
                stopped_by = "plateau"
                break
        if step % config.checkpoint_interval == 0:
            save_checkpoint(checkpoint_path, payload())
    if not curve or curve[-1].step != step:
        record()
    save_checkpoint(checkpoint_path, payload())
    ctx.progress(1.0, f"done: step {step} psnr {curve[-1].psnr:.2f} in {elapsed:.0f}s")
    return TrainResult(
        steps=step,
        wall_time_s=elapsed,
        final_loss=loss_value,
        final_psnr=curve[-1].psnr,
        curve=curve,
        checkpoint_path=checkpoint_path,
        resumed_from_step=start_step,
        stopped_by=stopped_by,
        extras={"threads": governor.history if governor is not None else [torch.get_num_threads()]},
    )


def _depth_term(model: NerfModel, depth_rays: DepthRays, config: TrainerConfig, gen: torch.Generator) -> torch.Tensor:
    assert isinstance(model, NerfWHashModel)  # TrainerConfig refuses the depth loss for other models
    cfg = config.sparse_depth
    rays = depth_rays.sample(cfg.rays_per_step, gen)
    band = (rays.depth * cfg.band).clamp_min(cfg.min_band_steps * model.step_size)
    return sparse_depth_loss(model.depth_weights(rays, band, gen), rays.depth, band, config.loss)


def _fraction(config: TrainerConfig, step: int, elapsed: float) -> float:
    f = step / config.max_steps
    if config.time_budget_s is not None:
        f = max(f, elapsed / config.time_budget_s)
    return min(1.0, f)


def _resume(path: Path, model: NerfModel, opt: torch.optim.Optimizer, dataset: RayDataset) -> tuple[int, float, list[TrainingCurvePoint]]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise InputError(f"checkpoint {path} has version {ckpt.get('version')}, expected {CHECKPOINT_VERSION}")
    if ckpt["image_names"] != dataset.names:
        raise InputError(f"checkpoint {path} was trained on other images: delete it to start over")
    if SceneBox(**ckpt["scene_box"]) != dataset.scene_box:
        raise InputError(f"checkpoint {path} has another scene box: delete it to start over")
    model.load_state_dict(ckpt["model"])
    opt.load_state_dict(ckpt["optimizer"])
    return int(ckpt["step"]), float(ckpt["elapsed_s"]), [TrainingCurvePoint(**p) for p in ckpt["curve"]]


def _train_rays_metric(dataset: RayDataset, config: TrainerConfig) -> EvalFn:
    rays = dataset.sample(config.eval_rays, torch.Generator().manual_seed(config.seed + 12345))
    return lambda model: eval_psnr_on_rays(model, rays)
