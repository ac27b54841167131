"""How close is the NeRF's density grid to the true geometry? The synthetic episode (shared/synthetic) knows it.

The episode's set is built in metres (ground_truth/scene.json: units "m"), so 1 scene unit = 1 m = 100 cm.
Our sfm stage runs on the episode (cached under --work); its cameras are aligned to the ground truth by the
similarity shared.geometry.camera_metrics.compare_camera_files computes (Umeyama on the camera centres).
NeRF-W then trains, with the same settings and steps, on
  sfm: our SfM cameras, scene box from our sparse points (what the pipeline does); the grid is compared
       after mapping it into the ground-truth frame by that similarity;
  gt:  the ground-truth cameras, scene box from the same sparse points mapped into the ground-truth frame.
The static density grid (services.nerf.export.density_grid) is thresholded by opacity: a voxel is occupied
when one voxel length of it is >= --opacity opaque, 1 - exp(-σ·L) >= opacity (σ >= ln 2 / L at 0.5, L the
voxel side); surface voxels are occupied voxels with a free 6-neighbour. Reported, in m and cm:
  accuracy     grid -> truth: distance from each surface-voxel centre to the nearest face of the set
               (analytic, StaticScene.surface_distance), for the surface voxels some camera sees (in its
               image and at most --visible-tolerance-voxels behind the true depth there; density behind
               walls or inside furniture is never observed); all surface voxels are reported too;
  completeness truth -> grid: distance from points the cameras see (ground-truth depth back-projected,
               person pixels dropped, every --stride-th pixel, inside the grid's box) to the nearest
               surface-voxel centre.
A "perfect" row voxelises the true set on the same grid (occupied = inside furniture or outside the room)
and scores it the same way: the floor the voxel size puts under both numbers.

    python -m bench.nerf.synthetic_density --threads 1 --steps 2000 --variants sfm,gt
    python -m bench.nerf.synthetic_density --threads 1 --steps 2000 --variants sfm,gt --box-include-cameras
Each variant's checkpoint is kept under --work, so variants can be trained in separate runs. The grids are
saved in the ground-truth frame (metres, σ per metre): --grid-out (gt cameras) and <stem>_sfm.npz (our SfM).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch

from bench.common import RESULTS, ensure_sfm, write_result
from bench.nerf.competitor import competing_process
from bench.nerf.fox import PrintContext
from services.nerf.config import NerfStageConfig
from services.nerf.data import load_dataset
from services.nerf.export import density_grid
from services.nerf.inspect import distance_summary, nearest_distances, occupied_mask, surface_mask, voxel_points
from services.nerf.trainer import load_model, train
from services.sfm.ply import read_ply_points
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.scene import SceneBox
from shared.geometry.camera_metrics import compare_camera_files
from shared.geometry.density_grid import DensityGrid, GridQuality, assess_grid, inside_grid, ray_termination_depth
from shared.geometry.similarity import Similarity
from shared.synthetic import StaticScene, SyntheticEpisodeConfig, generate_episode, load_static_scene

THRESHOLDS_M = (0.02, 0.05, 0.10)


def ensure_episode(root: Path, seed: int) -> None:
    if not (root / "episode.json").is_file():
        generate_episode(root, SyntheticEpisodeConfig(seed=seed))


def identity() -> Similarity:
    return Similarity(1.0, np.eye(3), np.zeros(3))


def seen_points(episode: Path, cameras: CamerasFile, names: list[str], stride: int) -> np.ndarray:
    """Ground-truth depth of every `stride`-th pixel, person pixels dropped, back-projected to world points.

    The synthetic renderer's depth is camera-space z at pixel centres (col + 0.5, row + 0.5).
    """
    frames = cameras.by_name()
    out = []
    for name in names:
        rays, z = set_pixel_rays(episode, frames[name], name, stride)
        c2w = frames[name].c2w()
        out.append((rays * z[:, None]) @ c2w[:3, :3].T + c2w[:3, 3])
    return np.concatenate(out)


def set_pixel_rays(episode: Path, frame, name: str, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-space rays (z = 1) through every `stride`-th pixel centre where the true depth of the set is known and
    no person covers it, and that true depth (camera z)."""
    stem = Path(name).stem
    depth = np.load(episode / "ground_truth" / "depth" / f"{stem}.npy")
    person = cv2.imread(str(episode / "masks" / f"{stem}.png"), cv2.IMREAD_GRAYSCALE)
    rows, cols = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    z = depth[rows, cols]
    keep = np.isfinite(z) & (z > 0)
    if person is not None:
        keep &= person[rows, cols] <= 127
    pix = np.stack([cols[keep] + 0.5, rows[keep] + 0.5, np.ones(int(keep.sum()))], axis=1)
    return pix @ np.linalg.inv(frame.K()).T, z[keep]


def visible_from_cameras(points: np.ndarray, episode: Path, cameras: CamerasFile, names: list[str],
                         tolerance_m: float) -> np.ndarray:
    """[N] bool: points some camera sees, i.e. in its image and no further than the true surface there
    (camera z <= ground-truth depth + `tolerance_m`). Points behind walls or inside furniture are not."""
    frames = cameras.by_name()
    seen = np.zeros(len(points), bool)
    for name in names:
        frame = frames[name]
        depth = np.load(episode / "ground_truth" / "depth" / f"{Path(name).stem}.npy")
        c2w = frame.c2w()
        cam = (np.asarray(points) - c2w[:3, 3]) @ c2w[:3, :3]
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (cam @ frame.K().T)[:, :2] / z[:, None]
        col, row = np.floor(uv[:, 0]), np.floor(uv[:, 1])  # pixel (col, row) covers [col, col + 1)
        ok = (z > 0) & (col >= 0) & (row >= 0) & (col < depth.shape[1]) & (row < depth.shape[0])
        idx = np.flatnonzero(ok)
        seen[idx] |= z[idx] <= depth[row[idx].astype(int), col[idx].astype(int)] + tolerance_m
    return seen


def ray_depth_errors(grid: DensityGrid, episode: Path, cameras: CamerasFile, names: list[str], stride: int) -> dict:
    """Relative depth error along the true cameras' pixel rays: where the grid first turns 50 % opaque against the
    renderer's true depth of the set (people dropped). `early` counts rays stopped before 95 % of the true depth
    (floaters, fog), `missed` rays the grid never stops."""
    frames = cameras.by_name()
    errors = []
    for name in names:
        frame = frames[name]
        cam, z = set_pixel_rays(episode, frame, name, stride)
        true_t = z * np.linalg.norm(cam, axis=1)
        c2w = frame.c2w()
        dirs = (cam / np.linalg.norm(cam, axis=1, keepdims=True)) @ c2w[:3, :3].T
        origins = np.broadcast_to(c2w[:3, 3], dirs.shape)
        hit = ray_termination_depth(grid, origins, dirs, 1.5 * true_t)
        errors.append((hit - true_t) / true_t)
    e = np.concatenate(errors)
    finite = np.isfinite(e)
    return {"rays": int(len(e)), "median_abs_rel": float(np.median(np.where(finite, np.abs(e), np.inf))),
            "within_5pct": float((np.abs(e) <= 0.05).mean()), "early": float((e < -0.05).mean()),
            "missed": float((~finite).mean()), "median_signed_rel": float(np.median(np.where(finite, e, np.inf)))}


def grid_in_frame(grid: DensityGrid, to_gt: Similarity) -> DensityGrid:
    """The same grid re-expressed in the ground-truth frame: σ per metre, world_to_grid composed with sim⁻¹."""
    w2g = grid.world_to_grid @ np.linalg.inv(to_gt.matrix())
    return DensityGrid.create(grid.sigma / to_gt.scale, w2g)


def score_grid(grid: DensityGrid, occupied: np.ndarray, scene: StaticScene, seen_gt: np.ndarray,
               visible: Callable[[np.ndarray], np.ndarray]) -> dict:
    """Accuracy (all surface voxels, and those the cameras see) and completeness, in metres, of a grid
    expressed in the ground-truth frame."""
    surf = voxel_points(grid, surface_mask(occupied))
    seen = seen_gt[inside_grid(grid, seen_gt)]
    acc = scene.surface_distance(surf) if len(surf) else np.zeros(0)
    vis = visible(surf) if len(surf) else np.zeros(0, bool)
    comp = nearest_distances(seen, surf)
    return {
        "occupied_voxels": int(occupied.sum()), "surface_voxels": int(len(surf)),
        "visible_surface_voxels": int(vis.sum()),
        "seen_points": int(len(seen_gt)), "seen_points_in_grid": int(len(seen)),
        "accuracy_all_m": distance_summary(acc, THRESHOLDS_M),
        "accuracy_m": distance_summary(acc[vis], THRESHOLDS_M), "completeness_m": distance_summary(comp, THRESHOLDS_M),
    }


def perfect_occupancy(grid: DensityGrid, scene: StaticScene) -> np.ndarray:
    centres = grid.voxel_centers_world()
    return scene.is_occupied(centres).reshape(grid.sigma.shape)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=RESULTS / "synthetic_density" / "work")
    ap.add_argument("--json", default=None, help="results JSON (default bench/results/nerf_synthetic_density.json)")
    ap.add_argument("--grid-out", type=Path, default=RESULTS / "synthetic_density_grid.npz")
    ap.add_argument("--variants", default="sfm,gt", help="comma-separated: sfm, gt")
    ap.add_argument("--seed", type=int, default=0, help="synthetic episode seed")
    ap.add_argument("--threads", default="1", help="torch threads while training, or auto (the stage's default)")
    ap.add_argument("--load", action="store_true", help="train beside one CPU-bound competing process")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--downscale", type=float, default=4.0, help="NeRF images (the stage's default)")
    ap.add_argument("--resolution", type=int, default=128, help="density grid voxels per side")
    ap.add_argument("--opacity", type=float, default=0.5, help="occupied: one voxel at least this opaque")
    ap.add_argument("--stride", type=int, default=4, help="every n-th ground-truth depth pixel")
    ap.add_argument("--visible-tolerance-voxels", type=float, default=2.0,
                    help="accuracy counts surface voxels at most this many voxels behind the true surface of a view")
    ap.add_argument("--box-include-cameras", action="store_true",
                    help="grow the scene box to hold the cameras (SceneBoxConfig.include_cameras); results and grids "
                         "get the suffix _boxcams")
    ap.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--fresh", action="store_true", help="retrain even if --work holds checkpoints")
    args = ap.parse_args(argv)
    threads = args.threads if args.threads == "auto" else int(args.threads)
    torch.set_num_threads(1 if threads == "auto" else threads)
    cv2.setNumThreads(1 if threads == "auto" else threads)
    variants = [v for v in args.variants.split(",") if v]
    if not set(variants) <= {"sfm", "gt"}:
        ap.error(f"unknown variants {variants}")
    episode, sfm_out = args.work / "episode", args.work / "sfm"
    ensure_episode(episode, args.seed)
    sfm_seconds = ensure_sfm(episode, sfm_out, {"sfm": {"num_threads": 1 if threads == "auto" else threads}})

    gt_cams = CamerasFile.model_validate_json((episode / "ground_truth" / "cameras.json").read_text())
    est_cams = CamerasFile.model_validate_json((sfm_out / keys.CAMERAS).read_text())
    cam_errors, sim = compare_camera_files(est_cams, gt_cams)  # sim: SfM frame -> ground-truth frame (metres)
    names = sorted({f.image_name for f in est_cams.registered()} & {f.image_name for f in gt_cams.registered()})
    scene = load_static_scene(episode / "ground_truth" / "scene.json")
    index = FrameIndex.model_validate_json((sfm_out / keys.FRAMES_INDEX).read_text())
    mask_names = {f.image_name: f.mask_name for f in index.frames}
    seen_gt = seen_points(episode, gt_cams, names, args.stride)
    points_sfm = read_ply_points(sfm_out / keys.SPARSE_POINTS)
    stage = NerfStageConfig()
    box_cfg = stage.scene_box.model_copy(update={"include_cameras": args.box_include_cameras})
    suffix = ("_boxcams" if args.box_include_cameras else "") + ("_load" if args.load else "")
    results: dict = {
        "scale": "1 scene unit = 1 m (the synthetic set is built in metres); cm = 100 x m",
        "threshold": f"occupied: 1 - exp(-sigma * L) >= {args.opacity} with L the voxel side",
        "seed": args.seed, "threads": args.threads, "steps": args.steps, "downscale": args.downscale,
        "resolution": args.resolution, "sfm_seconds": sfm_seconds, "frames": len(gt_cams.frames),
        "registered": len(names), "sfm_camera_errors": cam_errors.model_dump(exclude={"per_frame"}),
        "sfm_to_gt_scale": sim.scale, "variants": {},
        "sfm_report": json.loads((sfm_out / keys.SFM_REPORT).read_text()),
    }
    print(f"{len(names)}/{len(gt_cams.frames)} frames registered; SfM cameras vs truth: median rotation "
          f"{cam_errors.median_rotation_deg:.3f} deg, centre {100 * cam_errors.median_center_error:.2f} cm")

    rows = []
    for variant in variants:
        if variant == "sfm":
            cameras, to_gt = est_cams, sim
            centres = np.array([f.c2w()[:3, 3] for f in est_cams.registered()])
            box = SceneBox.from_points(points_sfm, centres, box_cfg)
        else:
            cameras, to_gt = gt_cams, identity()
            centres = np.array([f.c2w()[:3, 3] for f in gt_cams.registered()])
            box = SceneBox.from_points(sim.apply(points_sfm), centres, box_cfg)
        data = load_dataset(cameras, sfm_out / keys.FRAMES_PREFIX, box, names=names, mask_dir=sfm_out / keys.MASKS_PREFIX,
                            mask_names=mask_names, config=stage.data.model_copy(update={"downscale": args.downscale}))
        config = stage.trainer.model_copy(update={
            "max_steps": args.steps, "time_budget_s": None, "device": args.device, "threads": threads,
            "eval_interval": max(1, args.steps // 10), "checkpoint_interval": max(1, args.steps // 4)})
        ckpt = args.work / f"{variant}{suffix}.pt"
        if args.fresh:
            ckpt.unlink(missing_ok=True)
        with competing_process(args.load):
            result = train(config, data, PrintContext(variant), ckpt)
        model, _ = load_model(ckpt, args.device)
        own_grid = density_grid(model, args.resolution)
        frames = cameras.by_name()
        quality = assess_grid(own_grid, np.stack([frames[n].K() for n in names]),
                              np.stack([frames[n].c2w() for n in names]),
                              [(frames[n].width, frames[n].height) for n in names],
                              points_sfm if variant == "sfm" else sim.apply(points_sfm))
        grid = grid_in_frame(own_grid, to_gt)
        occupied = occupied_mask(grid, args.opacity)
        voxel_m = float(np.min(grid.voxel_size))

        def visible(points: np.ndarray) -> np.ndarray:
            return visible_from_cameras(points, episode, gt_cams, names, args.visible_tolerance_voxels * voxel_m)

        entry = {"steps": result.steps, "train_seconds": result.wall_time_s, "final_train_psnr": result.final_psnr,
                 "threads": result.extras.get("threads"), "loaded": args.load,
                 "depth_error": ray_depth_errors(grid, episode, gt_cams, names, args.stride),
                 "grid_quality": quality.model_dump(),
                 "resumed_from_step": result.resumed_from_step, "voxel_m": voxel_m,
                 "sigma_level_per_m": grid.opacity_level(args.opacity), "box_in_own_frame": box.model_dump(),
                 "model": score_grid(grid, occupied, scene, seen_gt, visible),
                 "perfect": score_grid(grid, perfect_occupancy(grid, scene), scene, seen_gt, visible)}
        out = args.grid_out.with_name(args.grid_out.stem + ("" if variant == "gt" else "_sfm") + suffix + ".npz")
        out.parent.mkdir(parents=True, exist_ok=True)
        grid.save(out)
        entry["grid_file"] = str(out)
        results["variants"][variant + suffix] = entry
        rows += [(variant + suffix, "model", entry["model"], voxel_m),
                 (variant + suffix, "perfect", entry["perfect"], voxel_m)]

    print("\naccuracy: visible surface voxels -> true faces (all surface voxels in brackets);"
          " completeness: seen true points -> surface voxels; distances in cm (1 scene unit = 1 m)")
    print(f"{'cameras':12s} {'grid':8s} {'voxel cm':>8s} {'surf vox':>15s} | {'acc med':>15s} {'acc p90':>15s}"
          f" {'acc<=5cm':>8s} | {'comp med':>8s} {'comp p90':>8s} {'comp<=5cm':>9s}")
    for variant, kind, s, voxel_m in rows:
        a, aa, c = s["accuracy_m"], s["accuracy_all_m"], s["completeness_m"]
        print(f"{variant:12s} {kind:8s} {100 * voxel_m:8.2f} {s['visible_surface_voxels']:7d} ({s['surface_voxels']:6d})"
              f" | {100 * a['median']:6.2f} ({100 * aa['median']:6.2f}) {100 * a['p90']:6.2f} ({100 * aa['p90']:6.2f})"
              f" {a['within_0.05']:8.3f} | {100 * c['median']:8.2f} {100 * c['p90']:8.2f} {c['within_0.05']:9.3f}")
    print(f"\n{'cameras':12s} {'steps':>6s} {'train s':>8s} {'threads':>8s} | depth error along true rays: "
          f"{'median':>7s} {'<=5%':>6s} {'early':>6s} {'missed':>6s} | grid quality: {'opaque seen':>11s} "
          f"{'pts hidden':>10s} trusted")
    for name, e in results["variants"].items():
        d, q = e["depth_error"], GridQuality.model_validate(e["grid_quality"])
        print(f"{name:12s} {e['steps']:6d} {e['train_seconds']:8.0f} {str(e['threads']):>8s} | {' ' * 28}"
              f"{100 * d['median_abs_rel']:6.2f}% {d['within_5pct']:6.3f} {d['early']:6.3f} {d['missed']:6.3f} | "
              f"{' ' * 14}{q.opaque_seen:11.3f} {q.points_hidden if q.points_hidden is not None else float('nan'):10.3f} "
              f"{q.trusted}")
    results["box_include_cameras"] = args.box_include_cameras
    write_result(results, args.json, "nerf_synthetic_density" + suffix)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
