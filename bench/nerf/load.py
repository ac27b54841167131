"""NeRF training under load, rendering beside training: steps/s and PSNR with and without one competing CPU-bound
process, 1 vs 2 vs auto torch threads, and render / evaluation times beside the training time.

Throughput: the conditions (threads x quiet/loaded) run interleaved in rounds of short bursts on one model, so a
machine whose background load drifts affects every condition alike; the table gives medians and ratios.
Quality (--quality-steps N): two runs of the stage's trainer to N steps, quiet and loaded, with held-out PSNR.
Rendering: held-out views and the orbit video at the stage's defaults, early-terminating segments vs the
training path (render_segment_steps 0), and the NeRF-W appearance protocol on the held-out views.

    python -m bench.nerf.load --cameras-from-transforms ../shared/data/fox/transforms.json --out load.json
    python -m bench.nerf.load --own-sfm bench/results/fox_sfm --quality-steps 5000 --out load.json  # our SfM
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import write_result
from bench.nerf.competitor import competing_process
from bench.nerf.fox import cameras_from_transforms, eval_psnr_on_rays_mean_app, own_sfm_cameras, split_names
from services.nerf.appearance import AppearanceConfig, evaluate_heldout
from services.nerf.config import DataConfig, NerfStageConfig, TrainerConfig
from services.nerf.data import RayDataset, load_dataset
from services.nerf.export import render_orbit_video, render_views
from services.nerf.trainer import load_model, train
from shared.contracts.cameras import CamerasFile
from shared.contracts.scene import SceneBox, SceneBoxConfig
from shared.stage_context import SilentContext

THREADS = ("1", "2", "auto")


def trainer_config(base: TrainerConfig, steps: int, threads: str, cap_s: float | None) -> TrainerConfig:
    return base.model_copy(update={  # "auto" here may take both cores: the governor at work
        "max_steps": steps, "time_budget_s": cap_s, "threads": threads if threads == "auto" else int(threads),
        "max_threads": max(2, base.max_threads),
        "eval_interval": 10**9, "checkpoint_interval": 10**9, "log_interval": 10**9})


def throughput(base: TrainerConfig, data: RayDataset, work: Path, rounds: int, burst: int, warmup: int) -> list[dict]:
    """Bursts of `burst` steps on one model (resumed from its checkpoint), every condition once per round in a
    shuffled order, after `warmup` unmeasured steps (the occupancy grid empties the air in the first hundreds)."""
    ckpt = work / "throughput.pt"
    ckpt.unlink(missing_ok=True)
    step = warmup
    train(trainer_config(base, step, "auto", None), data, SilentContext(), ckpt)
    conditions = [(t, loaded) for t in THREADS for loaded in (False, True)]
    rows = []
    rng = random.Random(0)
    for r in range(rounds):
        rng.shuffle(conditions)
        for threads, loaded in conditions:
            before = torch.load(ckpt, weights_only=False)["elapsed_s"]
            step += burst
            with competing_process(loaded):
                result = train(trainer_config(base, step, threads, None), data, SilentContext(), ckpt)
            rows.append({"round": r, "threads": threads, "loaded": loaded,
                         "steps_per_s": burst / max(result.wall_time_s - before, 1e-9),
                         "threads_used": result.extras.get("threads")})
            print(f"  round {r} threads {threads:4s} {'loaded' if loaded else 'quiet '} "
                  f"{rows[-1]['steps_per_s']:6.2f} steps/s (threads used {rows[-1]['threads_used']})", flush=True)
    return rows


def summarise(rows: list[dict]) -> dict:
    med = {f"{t}_{'loaded' if l else 'quiet'}": statistics.median(
        r["steps_per_s"] for r in rows if r["threads"] == t and r["loaded"] == l) for t in THREADS for l in (False, True)}
    ratios = {f"{t}_loaded_over_quiet": med[f"{t}_loaded"] / med[f"{t}_quiet"] for t in THREADS}
    ratios["2_over_1_quiet"] = med["2_quiet"] / med["1_quiet"]
    ratios["auto_loaded_over_1_quiet"] = med["auto_loaded"] / med["1_quiet"]
    ratios["auto_loaded_over_best_quiet"] = med["auto_loaded"] / max(med["1_quiet"], med["2_quiet"])
    return {"median_steps_per_s": med, "ratios": ratios}


def quality_runs(base: TrainerConfig, data: RayDataset, held: RayDataset, work: Path, steps: int, cap_s: float,
                 eval_rays: int) -> dict:
    rays = held.sample(min(eval_rays, held.num_rays), torch.Generator().manual_seed(7))
    out = {}
    for loaded in (False, True):
        label = "loaded" if loaded else "quiet"
        ckpt = work / f"quality_{label}.pt"
        ckpt.unlink(missing_ok=True)
        ctx = SilentContext()
        t0 = time.perf_counter()
        with competing_process(loaded):
            result = train(trainer_config(base, steps, "auto", cap_s).model_copy(update={"eval_interval": steps}),
                           data, ctx, ckpt, eval_fn=lambda m: eval_psnr_on_rays_mean_app(m, rays))
        out[label] = {"steps": result.steps, "train_s": result.wall_time_s, "wall_s": time.perf_counter() - t0,
                      "steps_per_s": result.steps / result.wall_time_s, "quick_heldout_psnr": result.final_psnr,
                      "stopped_by": result.stopped_by, "threads": result.extras.get("threads"),
                      "warnings": ctx.warnings, "checkpoint": str(ckpt)}
        print(f"  {label}: {result.steps} steps in {result.wall_time_s:.0f}s, held-out {result.final_psnr:.2f} dB, "
              f"threads {result.extras.get('threads')}", flush=True)
    out["psnr_loss_db"] = out["quiet"]["quick_heldout_psnr"] - out["loaded"]["quick_heldout_psnr"]
    out["steps_per_s_ratio"] = out["loaded"]["steps_per_s"] / out["quiet"]["steps_per_s"]
    return out


def render_times(ckpt: Path, cameras: CamerasFile, views: RayDataset, held: RayDataset, stage: NerfStageConfig,
                 work: Path, appearance: AppearanceConfig, orbit_frames: int) -> dict:
    """Seconds for the stage's held-out renders and orbit video at its defaults (`orbit_frames` of its frames:
    the stage's total is s/frame x video_frames), both marching paths, and the appearance protocol
    (early-terminating path) on every held-out image."""
    out: dict = {}
    for label, segment in (("segments", None), ("training_path", 0)):
        model, _ = load_model(ckpt, "cpu")
        if segment is not None:
            model.config.render_segment_steps = segment
        t0 = time.perf_counter()
        render_views(model, views, work / f"renders_{label}")
        t1 = time.perf_counter()
        done: list[float] = []

        def on_frame(i: int, n: int) -> None:
            done.append(time.perf_counter())
            if len(done) >= orbit_frames:
                raise _EnoughFrames

        try:
            render_orbit_video(model, cameras, work / f"orbit_{label}.mp4", stage.video_frames, stage.video_width,
                               on_frame=on_frame)
        except _EnoughFrames:
            pass
        per_frame = (done[-1] - t1) / len(done)
        out[label] = {"heldout_s": t1 - t0, "heldout_views": views.num_images, "orbit_frames_timed": len(done),
                      "orbit_s_per_frame": per_frame, "orbit_s": per_frame * stage.video_frames}
        print(f"  {label}: {views.num_images} held-out views {t1 - t0:.1f}s, orbit {per_frame:.2f} s/frame "
              f"(x {stage.video_frames} frames = {per_frame * stage.video_frames:.0f}s)", flush=True)
    model, _ = load_model(ckpt, "cpu")
    t0 = time.perf_counter()
    scores = evaluate_heldout(model, held, appearance)
    out["appearance_protocol"] = {"images": held.num_images, "seconds": time.perf_counter() - t0,
                                  "psnr": float(np.mean([s.psnr for s in scores]))}
    return out


class _EnoughFrames(Exception):
    pass


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--cameras-from-transforms", type=Path, help="instant-ngp transforms.json (fox)")
    src.add_argument("--own-sfm", type=Path, metavar="DIR", help="our SfM stage on fox into DIR (reused)")
    ap.add_argument("--downscale", type=float, default=NerfStageConfig().data.downscale)
    ap.add_argument("--holdout-every", type=int, default=8)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--burst", type=int, default=40, help="steps per measured burst")
    ap.add_argument("--warmup", type=int, default=300, help="unmeasured steps before the bursts")
    ap.add_argument("--quality-steps", type=int, default=0, help="also train quiet and loaded to this many steps")
    ap.add_argument("--quality-cap-s", type=float, default=NerfStageConfig().trainer.time_budget_s)
    ap.add_argument("--eval-rays", type=int, default=16384)
    ap.add_argument("--skip-throughput", action="store_true")
    ap.add_argument("--orbit-frames", type=int, default=NerfStageConfig().video_frames,
                    help="orbit frames to time (the stage's total is scaled from s/frame)")
    ap.add_argument("--checkpoint", type=Path, help="time the renders on this trained fox model (a checkpoint of "
                    "the stage's trainer on the same split) instead of the throughput model; its training seconds "
                    "are the denominator of render_over_training")
    ap.add_argument("--work-dir", type=Path)
    ap.add_argument("--out", default=None, help="results JSON (default bench/results/nerf_load.json)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="nerf_load_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.own_sfm is not None:
        cams_path, image_dir, points_path = own_sfm_cameras(args.own_sfm)
        cameras = CamerasFile.model_validate_json(cams_path.read_text())
        centers = np.stack([f.c2w()[:3, 3] for f in cameras.registered()])
        box = SceneBox.from_points(np.load(points_path), centers, SceneBoxConfig())
        data_cfg = DataConfig(downscale=args.downscale)
    else:
        if not args.cameras_from_transforms.is_file():
            print(f"skipped: {args.cameras_from_transforms} not found (the fox data set)")
            return 0
        cameras, image_dir, box = cameras_from_transforms(args.cameras_from_transforms, args.downscale, work, True)
        data_cfg = DataConfig(downscale=1.0)
    train_names, held_names = split_names([f.image_name for f in cameras.registered()], args.holdout_every)
    data = load_dataset(cameras, image_dir, box, train_names, config=data_cfg)
    held = load_dataset(cameras, image_dir, box, held_names, config=data_cfg)
    stage = NerfStageConfig()
    h, w = data.sizes[0]
    results: dict = {"images": [w, h], "train_images": len(train_names), "heldout_images": held_names,
                     "machine_cores": os.cpu_count(), "note": "ratios within one run; timings are the "
                     "machine's of the moment"}
    print(f"{len(train_names)} training / {len(held_names)} held-out images at {w}x{h}")
    if not args.skip_throughput:
        print("== throughput (interleaved bursts)")
        rows = throughput(stage.trainer, data, work, args.rounds, args.burst, args.warmup)
        results["throughput"] = {"rows": rows, **summarise(rows)}
    ckpt = args.checkpoint or work / "throughput.pt"
    train_s = float(torch.load(ckpt, weights_only=False)["elapsed_s"]) if args.checkpoint else None
    if args.quality_steps > 0:
        print(f"== quality: {args.quality_steps} steps quiet, then loaded")
        results["quality"] = quality_runs(stage.trainer, data, held, work, args.quality_steps, args.quality_cap_s,
                                          args.eval_rays)
        ckpt = Path(results["quality"]["quiet"]["checkpoint"])
        train_s = results["quality"]["quiet"]["train_s"]
    if ckpt.is_file():
        print("== rendering at the stage's defaults")
        views = load_dataset(cameras, image_dir, box, held_names[: stage.heldout_renders], config=data_cfg)
        results["render"] = render_times(ckpt, cameras, views, held, stage, work, AppearanceConfig(), args.orbit_frames)
        if train_s is not None:
            r = results["render"]
            results["train_s"] = train_s
            results["render_over_training"] = {
                "segments": (r["segments"]["heldout_s"] + r["segments"]["orbit_s"]) / train_s,
                "training_path": (r["training_path"]["heldout_s"] + r["training_path"]["orbit_s"]) / train_s,
                "appearance_protocol": r["appearance_protocol"]["seconds"] / train_s}

    if "throughput" in results:
        med, ratios = results["throughput"]["median_steps_per_s"], results["throughput"]["ratios"]
        print("\nsteps/s (median of the bursts)   quiet   loaded   loaded/quiet")
        for t in THREADS:
            print(f"  threads {t:4s}                 {med[f'{t}_quiet']:6.2f}   {med[f'{t}_loaded']:6.2f}   "
                  f"{ratios[f'{t}_loaded_over_quiet']:6.2f}")
        print(f"  2 threads / 1 thread, quiet: {ratios['2_over_1_quiet']:.2f}; auto loaded / best quiet: "
              f"{ratios['auto_loaded_over_best_quiet']:.2f}")
    if "quality" in results:
        q = results["quality"]
        print(f"\nquality: quiet {q['quiet']['quick_heldout_psnr']:.2f} dB ({q['quiet']['steps']} steps, "
              f"{q['quiet']['train_s']:.0f}s), loaded {q['loaded']['quick_heldout_psnr']:.2f} dB "
              f"({q['loaded']['steps']} steps, {q['loaded']['train_s']:.0f}s): loss {q['psnr_loss_db']:.2f} dB, "
              f"steps/s ratio {q['steps_per_s_ratio']:.2f}")
    if "render" in results:
        r = results["render"]
        print("\nrender                     held-out s   orbit s   orbit s/frame")
        for label in ("segments", "training_path"):
            print(f"  {label:24s} {r[label]['heldout_s']:10.1f} {r[label]['orbit_s']:9.1f} "
                  f"{r[label]['orbit_s_per_frame']:10.2f}")
        print(f"  appearance protocol: {r['appearance_protocol']['images']} images "
              f"{r['appearance_protocol']['seconds']:.1f}s")
        if "render_over_training" in results:
            print(f"  over the training time: {results['render_over_training']}")
    write_result(results, args.out, "nerf_load")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
