"""Speed / quality benchmark: hash-grid NeRF-W vs the plain NeRF-W baseline under one wall-clock budget.

Both train on every image but every `--holdout-every`-th; held-out views are scored with the NeRF-W
appearance protocol (embedding fitted on the left half, PSNR/SSIM on the right half). During
training a quick held-out PSNR (mean appearance, fixed random pixels) gives the PSNR-vs-time curves.

    python -m bench.nerf.fox --cameras-from-transforms /work/shared/data/fox/data/nerf/fox/transforms.json \\
        --budget-s 120 --threads 1 --downscale 4 --out results.json
    python -m bench.nerf.fox --cameras cameras.json --images frames/ --points points.npy --budget-s 600
    python -m bench.nerf.fox --own-sfm bench/results/fox_sfm --downscale 2 --budget-s 600   # our SfM cameras
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from bench.common import write_result
from services.nerf.appearance import AppearanceConfig, evaluate_heldout
from services.nerf.baseline import BaselineModelConfig
from services.nerf.config import NerfStageConfig
from services.nerf.data import DataConfig, RayBundle, RayDataset, downscale_intrinsics, load_dataset, read_rgb
from services.nerf.models import HashModelConfig
from services.nerf.trainer import TrainerConfig, eval_psnr_on_rays, train
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.scene import SceneBox, SceneBoxConfig, TrainingCurvePoint
from shared.geometry.conventions import opengl_to_opencv_c2w
from shared.stage_context import SilentContext

class PrintContext(SilentContext):
    """Prints progress at most every `every_s` seconds."""

    def __init__(self, label: str, every_s: float = 10.0) -> None:
        super().__init__()
        self.label, self.every_s, self._last = label, every_s, 0.0

    def progress(self, fraction: float, message: str) -> None:
        super().progress(fraction, message)
        now = time.time()
        if now - self._last >= self.every_s or fraction >= 1.0:
            print(f"  [{self.label}] {fraction:5.1%} {message}", flush=True)
            self._last = now


def cameras_from_transforms(path: Path, downscale: float, work: Path, undistort: bool) -> tuple[CamerasFile, Path, SceneBox]:
    """instant-ngp transforms.json (OpenGL axes) -> OpenCV CamerasFile over resized (undistorted) images."""
    doc = json.loads(path.read_text())
    w0, h0 = int(doc["w"]), int(doc["h"])
    K0 = np.array([[doc["fl_x"], 0, doc["cx"]], [0, doc["fl_y"], doc["cy"]], [0, 0, 1.0]])
    dist = np.array([doc.get(k, 0.0) for k in ("k1", "k2", "p1", "p2")])
    out_dir = work / "images"
    out_dir.mkdir(parents=True, exist_ok=True)
    frames = []
    for f in doc["frames"]:
        src = path.parent / f["file_path"]
        if not src.is_file():
            continue  # fox lists 67 frames but ships 50 images
        im = read_rgb(src)
        size = (round(w0 / downscale), round(h0 / downscale))
        im = cv2.resize(im, size, interpolation=cv2.INTER_AREA)
        K = downscale_intrinsics(K0, (w0, h0), size)
        if undistort and np.any(dist != 0):
            im = cv2.undistort(im, K, dist)
        name = Path(f["file_path"]).stem + ".png"
        cv2.imwrite(str(out_dir / name), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        c2w = opengl_to_opencv_c2w(np.asarray(f["transform_matrix"], dtype=float))
        frames.append(
            CameraFrame(image_name=name, width=size[0], height=size[1], intrinsics=K.tolist(), camtoworld=c2w.tolist(), registered=True)
        )
    # instant-ngp maps x -> 0.33 x + 0.5 and renders the cube of side aabb_scale around 0.5.
    half = float(doc.get("aabb_scale", 1)) / 2.0 / 0.33
    box = SceneBox(aabb_min=(-half,) * 3, aabb_max=(half,) * 3)
    return CamerasFile(frames=frames), out_dir, box


def own_sfm_cameras(work: Path) -> tuple[Path, Path, Path]:
    """Our SfM stage on fox at half resolution (540x960), once: cameras.json, frames folder, sparse points."""
    from bench.sfm.benchmark import prepare_fox
    from services.pipeline.embedded import run_embedded
    from services.sfm.ply import read_ply_points
    from shared.contracts import artifacts as keys

    out = work / "out"
    if not (out / keys.CAMERAS).is_file():
        episode = prepare_fox(work / "episode", 0.5)
        print(f"running our SfM stage on {episode} -> {out}", flush=True)
        run_embedded(episode, out, ["sfm"], progress=False)
    points = work / "points3d.npy"
    np.save(points, read_ply_points(out / keys.SPARSE_POINTS))
    return out / keys.CAMERAS, out / keys.FRAMES_PREFIX.rstrip("/"), points


def split_names(names: list[str], every: int) -> tuple[list[str], list[str]]:
    names = sorted(names)
    held = [n for i, n in enumerate(names) if i % every == 0]
    return [n for n in names if n not in held], held


def early_eval_times(budget_s: float, every_s: float) -> list[float]:
    """Doubling times from 2 s up to the first regular point: the time to reach a PSNR is read off the curve."""
    times, t = [], 2.0
    while t < min(every_s, budget_s):
        times.append(t)
        t *= 2.0
    return times


def time_to_reach(curve: list[TrainingCurvePoint], target: float) -> float | None:
    for p in curve:
        if p.psnr >= target:
            return p.time_s
    return None


def run_model(
    label: str,
    config: TrainerConfig,
    train_data: RayDataset,
    eval_data: RayDataset,
    eval_rays: int,
    appearance: AppearanceConfig,
    work: Path,
    full_eval: bool = True,
) -> dict:
    rays = eval_data.sample(min(eval_rays, eval_data.num_rays), torch.Generator().manual_seed(7))

    def quick_heldout(model) -> float:
        return eval_psnr_on_rays_mean_app(model, rays)

    print(f"== {label}: training to step {config.max_steps} (cap {config.time_budget_s:.0f}s)", flush=True)
    result = train(config, train_data, PrintContext(label), work / f"{label}.pt", eval_fn=quick_heldout)
    from services.nerf.trainer import load_model

    out = {
        "steps": result.steps,
        "train_time_s": result.wall_time_s,
        "curve": [p.model_dump() for p in result.curve],
        "quick_heldout_psnr": result.curve[-1].psnr,
        "psnr": None,
        "ssim": None,
    }
    if full_eval:
        model, _ = load_model(result.checkpoint_path, config.device)
        t0 = time.time()
        scores = evaluate_heldout(model, eval_data.to(next(model.parameters()).device), appearance)
        out["heldout"] = [s.__dict__ for s in scores]
        out["psnr"] = float(np.mean([s.psnr for s in scores]))
        out["ssim"] = float(np.mean([s.ssim for s in scores]))
        out["eval_time_s"] = time.time() - t0
    return out


def eval_psnr_on_rays_mean_app(model, rays: RayBundle) -> float:
    """Held-out PSNR with the mean training appearance (what the curve tracks)."""
    return eval_psnr_on_rays(model, rays.to(next(model.parameters()).device), appearance=model.mean_appearance())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--cameras", type=Path, help="cameras.json (sitcoms3d.cameras/v1)")
    src.add_argument("--cameras-from-transforms", type=Path, help="instant-ngp transforms.json (e.g. fox)")
    src.add_argument("--own-sfm", type=Path, metavar="DIR",
                     help="run our SfM stage on fox at half resolution into DIR (kept: reruns reuse it)")
    ap.add_argument("--images", type=Path, help="image folder for --cameras")
    ap.add_argument("--points", type=Path, help=".npy Nx3 sparse points for the scene box (--cameras)")
    ap.add_argument("--steps", type=int, default=NerfStageConfig().trainer.max_steps,
                    help="our model's training target (the stage's default); the baseline trains for --budget-s")
    ap.add_argument("--budget-s", type=float, default=600.0, help="the baseline's budget, and our model's time cap")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the stage's default picks them: auto)")
    ap.add_argument("--downscale", type=float, default=4.0)
    ap.add_argument("--holdout-every", type=int, default=8)
    ap.add_argument("--out", default=None, help="results JSON (default bench/results/nerf_fox.json)")
    ap.add_argument("--work-dir", type=Path, help="checkpoints and resized images (default: a temp dir)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--batch-rays", type=int, default=256)
    ap.add_argument("--baseline-batch-rays", type=int, default=1024)
    ap.add_argument("--baseline-width", type=int, default=256)
    ap.add_argument("--baseline-depth", type=int, default=8)
    ap.add_argument("--baseline-samples", type=int, default=64, help="coarse and fine samples per ray each")
    ap.add_argument("--curve-points", type=int, default=12, help="held-out PSNR evaluations per run")
    ap.add_argument("--eval-rays", type=int, default=16384)
    ap.add_argument("--appearance-steps", type=int, default=40)
    ap.add_argument("--appearance-batch", type=int, default=1024)
    ap.add_argument("--no-undistort", action="store_true")
    ap.add_argument("--skip-baseline", action="store_true")
    ap.add_argument("--skip-ours", action="store_true")
    ap.add_argument("--resume", action="store_true", help="keep checkpoints in --work-dir (continue / re-evaluate)")
    ap.add_argument("--no-eval", action="store_true", help="skip the appearance-protocol evaluation")
    ap.add_argument("--model", type=HashModelConfig.model_validate_json, default=HashModelConfig(), metavar="JSON",
                    help='our model\'s config (HashModelConfig as JSON), e.g. \'{"steps_per_diagonal": 256}\'')
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    work = args.work_dir or Path(tempfile.mkdtemp(prefix="nerf_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    if not args.resume:
        for stale in ("ours.pt", "baseline.pt"):
            (work / stale).unlink(missing_ok=True)  # a benchmark starts from scratch

    if args.own_sfm is not None:
        args.cameras, args.images, args.points = own_sfm_cameras(args.own_sfm)
    # After our SfM stage: MediaPipe graphs built while denormals are flushed fail in XNNPack (its person masker
    # died so here before); train() sets the flag for training itself, this keeps the rest of the bench as it was.
    torch.set_flush_denormal(True)
    if args.cameras_from_transforms is not None:
        cameras, image_dir, box = cameras_from_transforms(
            args.cameras_from_transforms, args.downscale, work, not args.no_undistort
        )
        data_cfg = DataConfig(downscale=1.0)
    else:
        if args.images is None:
            ap.error("--cameras needs --images")
        cameras = CamerasFile.model_validate_json(args.cameras.read_text())
        image_dir = args.images
        centers = np.stack([f.c2w()[:3, 3] for f in cameras.registered()])
        points = np.load(args.points) if args.points else None
        box = SceneBox.from_points(points, centers, SceneBoxConfig(include_cameras=points is None))
        data_cfg = DataConfig(downscale=args.downscale)

    train_names, held_names = split_names([f.image_name for f in cameras.registered()], args.holdout_every)
    train_data = load_dataset(cameras, image_dir, box, train_names, config=data_cfg)
    eval_data = load_dataset(cameras, image_dir, box, held_names, config=data_cfg)
    h, w = train_data.sizes[0]
    print(f"{len(train_names)} training / {len(held_names)} held-out images at {w}x{h}, box {box.aabb_min}..{box.aabb_max}")

    every_s = args.budget_s / args.curve_points
    early_s = early_eval_times(args.budget_s, every_s)
    appearance = AppearanceConfig(steps=args.appearance_steps, batch_rays=args.appearance_batch)
    results: dict = {
        "budget_s": args.budget_s,
        "threads": args.threads,
        "downscale": args.downscale,
        "image_size": [w, h],
        "train_images": len(train_names),
        "heldout_images": held_names,
        "device": str(args.device),
    }
    runs = []
    if not args.skip_ours:
        cfg = TrainerConfig(
            model=args.model, batch_rays=args.batch_rays, time_budget_s=args.budget_s, max_steps=args.steps,
            eval_interval=max(1, args.steps // args.curve_points), eval_at_s=early_s, checkpoint_interval=10**9,
            device=args.device, threads=args.threads,
        )
        runs.append(("ours", cfg))
    if not args.skip_baseline:
        bcfg = TrainerConfig(
            model=BaselineModelConfig(
                width=args.baseline_width, depth=args.baseline_depth,
                num_coarse=args.baseline_samples, num_fine=args.baseline_samples,
            ),
            batch_rays=args.baseline_batch_rays, lr=5e-4, lr_final_ratio=0.1, time_budget_s=args.budget_s,
            max_steps=10**9, eval_interval=10**9, eval_every_s=every_s, eval_at_s=early_s, checkpoint_interval=10**9,
            device=args.device, threads=args.threads,
        )
        runs.append(("baseline", bcfg))
    for label, cfg in runs:
        results[label] = run_model(label, cfg, train_data, eval_data, args.eval_rays, appearance, work, not args.no_eval)
        results[label]["config"] = cfg.model_dump()

    print("\nmodel      steps  train_s  quick PSNR  protocol PSNR  SSIM")
    for label, _ in runs:
        r = results[label]
        full = "        n/a    n/a" if r["psnr"] is None else f"{r['psnr']:13.2f}  {r['ssim']:.4f}"
        print(f"{label:9s} {r['steps']:6d} {r['train_time_s']:8.1f} {r['quick_heldout_psnr']:11.2f}  {full}")
    for label, _ in runs:
        print(f"\n{label} curve (train seconds -> quick held-out PSNR):")
        for p in results[label]["curve"]:
            print(f"  {p['time_s']:7.1f}s  step {p['step']:6d}  {p['psnr']:6.2f} dB")
    if "ours" in results and "baseline" in results:
        target = results["baseline"]["curve"][-1]["psnr"]
        t_ours = time_to_reach([TrainingCurvePoint(**p) for p in results["ours"]["curve"] if p["step"] > 0], target)
        # The baseline's own first time at its final value (its best may come before the end).
        t_base = time_to_reach([TrainingCurvePoint(**p) for p in results["baseline"]["curve"]], target)
        results["baseline_final_quick_psnr"] = target
        results["ours_time_to_baseline_final_s"] = t_ours
        results["speedup_to_baseline_final"] = (t_base / max(t_ours, 1e-9)) if t_ours is not None else None
        print(f"\nours reaches the baseline's final quick PSNR ({target:.2f} dB) after {t_ours}s "
              f"(baseline: {t_base:.0f}s) -> speed-up {results['speedup_to_baseline_final']}")
    write_result(results, args.out, "nerf_fox")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
