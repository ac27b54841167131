"""The NeRF stage: registered frames + cameras → NeRF-W of the static set, its density grid, renders, an orbit
video, a mesh.

`main(conf, run)` reads the SfM artifacts from the run's store and writes its own there.
Training checkpoints go to the store as they are written, so a re-delivered or restarted task resumes.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from services.nerf.config import NerfStageConfig
from services.nerf.data import DepthRays, RayDataset, load_dataset, sparse_depth_rays
from services.nerf.export import (density_grid, gltf_from_world, mesh_surface, orbit_intrinsics, render_orbit_video,
                                  render_views, viewer_mesh_extras, write_mesh)
from services.nerf.threads import torch_threads
from services.nerf.trainer import load_model, train
from services.nerf.views import count_mask_pixels, select_views
from services.sfm.colmap_text import read_sparse_tracks
from services.sfm.ply import read_ply_points
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.jobs import Stage
from shared.contracts.scene import NerfTraining, RenderTimes, SceneBox, SelectedViews
from shared.errors import InputError, MissingArtifact, Sitcoms3dError
from shared.geometry.conventions import camera_up
from shared.geometry.density_grid import assess_grid
from shared.geometry.grid_quality import GridQuality
from shared.stage_context import ScaledContext, StageContext, raise_if_cancelled
from shared.stage_contract import StageRun, StageSpec, StageSummary
from shared.store.base import ObjectStore


class NerfSummary(StageSummary):
    views: int
    steps: int
    train_seconds: float
    final_psnr: float
    target_steps: int
    stopped_by: str  # "max_steps" (the target), "plateau", or "time_budget" (the cap cut it short: a job warning)
    resumed_from_step: int
    threads: list[int]  # torch threads while training (each change of the free-core count)
    render_seconds: float  # held-out renders and the orbit video (each in nerf/training.json `renders`)
    heldout_render_seconds: float = 0.0
    orbit_seconds: float = 0.0
    grid_quality: GridQuality
    depth_rays: int = 0  # sparse depth rays trained on (0: the depth loss is off, or no SfM tracks)


class CheckpointSync:
    """Passes progress on and copies the trainer's checkpoint to the store whenever a newer one appears."""

    def __init__(self, inner: StageContext, local: Path, store: ObjectStore, interval_s: float) -> None:
        self.inner, self.local, self.store, self.interval_s = inner, local, store, interval_s
        self._uploaded_mtime = 0.0
        self._last = 0.0

    def sync(self, force: bool = False) -> None:
        if not self.local.exists():
            return
        mtime = self.local.stat().st_mtime
        if mtime > self._uploaded_mtime and (force or time.monotonic() - self._last >= self.interval_s):
            self.store.put_file(keys.NERF_CHECKPOINT, self.local)
            self._uploaded_mtime, self._last = mtime, time.monotonic()

    def progress(self, fraction: float, message: str) -> None:
        self.inner.progress(fraction, message)
        self.sync()

    def warn(self, message: str) -> None:
        self.inner.warn(message)

    def cancelled(self) -> bool:
        return self.inner.cancelled()


def _fetch_inputs(store: ObjectStore, tmp: Path) -> tuple[CamerasFile, dict[str, str | None], np.ndarray | None]:
    if not store.exists(keys.CAMERAS):
        raise MissingArtifact("the NeRF stage needs cameras.json: run the sfm stage first (or supply cameras)")
    cameras = store.get_model(keys.CAMERAS, CamerasFile)
    if len(cameras.registered()) < 2:
        raise InputError(f"the NeRF stage needs at least 2 registered frames, cameras.json has "
                         f"{len(cameras.registered())}")
    index = store.get_model(keys.FRAMES_INDEX, FrameIndex) if store.exists(keys.FRAMES_INDEX) else None
    mask_names = {f.image_name: f.mask_name for f in index.frames} if index else {}
    for f in cameras.registered():
        store.get_file(keys.FRAMES_PREFIX + f.image_name, tmp / "frames" / f.image_name)
        mask = mask_names.get(f.image_name)
        if mask and store.exists(keys.MASKS_PREFIX + mask):
            store.get_file(keys.MASKS_PREFIX + mask, tmp / "masks" / mask)
    points = None
    if store.exists(keys.SPARSE_POINTS):
        store.get_file(keys.SPARSE_POINTS, tmp / "points3d.ply")
        points = read_ply_points(tmp / "points3d.ply")
    return cameras, mask_names, points


def _depth_rays(store: ObjectStore, tmp: Path, dataset: RayDataset, conf: NerfStageConfig, ctx: StageContext
                ) -> DepthRays | None:
    """Depth rays through the SfM model's points from the training images that saw them, where the loss asks."""
    if not conf.trainer.uses_sparse_depth:
        return None
    files = ("images.txt", "points3D.txt")
    if not all(store.exists(keys.SFM_MODEL_TEXT + f) for f in files):
        # Known cameras come without points: nothing to say. Points without their tracks are worth a warning.
        if store.exists(keys.SPARSE_POINTS):
            ctx.warn("no SfM text model (sfm/model/text/) beside the sparse points: the NeRF trains without its "
                     "sparse depth loss")
        return None
    for f in files:
        store.get_file(keys.SFM_MODEL_TEXT + f, tmp / "sfm_text" / f)
    try:
        tracks = read_sparse_tracks(tmp / "sfm_text")
    except InputError as exc:
        ctx.warn(f"the SfM text model does not read ({exc}): the NeRF trains without its sparse depth loss")
        return None
    rays = sparse_depth_rays(dataset, tracks, conf.trainer.sparse_depth)
    if len(rays) == 0:
        ctx.warn("no SfM point gives a depth ray (none seen by a training view off the person masks, inside the scene "
                 "box, with a long enough track and a small enough error): no sparse depth loss")
    return rays


def main(conf: NerfStageConfig, run: StageRun) -> NerfSummary:
    store, ctx, tmp = run.store, run.ctx, run.work_dir
    ctx.progress(0.0, "fetching frames and cameras")
    cameras, mask_names, points = _fetch_inputs(store, tmp)
    registered = cameras.registered()
    names = [f.image_name for f in registered]
    mask_pixels = count_mask_pixels(tmp / "masks", names, mask_names)
    views = select_views(cameras, mask_pixels, conf.views)
    store.put_json(keys.NERF_VIEWS, SelectedViews(views=views, person_pixels={n: mask_pixels[n] for n in views}))
    centres = np.array([f.c2w()[:3, 3] for f in registered])
    up = camera_up(np.array([f.c2w() for f in registered])) if conf.scene_box.gravity_aligned else None
    box = SceneBox.from_points(points, centres, conf.scene_box, up)
    store.put_bytes(keys.NERF_SCENE_BOX, box.to_json().encode())
    raise_if_cancelled(ctx)

    ctx.progress(0.03, f"loading {len(views)} training views")
    dataset = load_dataset(cameras, tmp / "frames", box, names=views, mask_dir=tmp / "masks",
                           mask_names=mask_names, config=conf.data)
    depth_rays = _depth_rays(store, tmp, dataset, conf, ctx)
    checkpoint = tmp / "checkpoint.pt"
    if store.exists(keys.NERF_CHECKPOINT):
        store.get_file(keys.NERF_CHECKPOINT, checkpoint)
    sync = CheckpointSync(ctx, checkpoint, store, conf.checkpoint_sync_s)
    try:
        result = train(conf.trainer, dataset, ScaledContext(sync, 0.05, 0.85), checkpoint, depth_rays=depth_rays)
    finally:
        sync.sync(force=True)  # a cancelled or failed run keeps what it learnt
    written = [keys.NERF_VIEWS, keys.NERF_SCENE_BOX, keys.NERF_CHECKPOINT]
    training = NerfTraining(
        steps=result.steps, train_seconds=result.wall_time_s, final_psnr=result.final_psnr,
        final_loss=result.final_loss, stopped_by=result.stopped_by, resumed_from_step=result.resumed_from_step,
        curve=result.curve)
    store.put_json(keys.NERF_TRAINING, training)
    written.append(keys.NERF_TRAINING)

    raise_if_cancelled(ctx)
    ctx.progress(0.87, f"density grid {conf.grid_resolution}^3")
    model, _ = load_model(checkpoint, conf.trainer.device)
    grid = density_grid(model, conf.grid_resolution)
    by_name = cameras.by_name()
    seen = [by_name[n] for n in views]
    quality = assess_grid(grid, np.stack([f.K() for f in seen]), np.stack([f.c2w() for f in seen]),
                          [(f.width, f.height) for f in seen], points, conf.grid_quality)
    if not quality.trusted:
        ctx.warn(f"the density grid is not trusted as the set's geometry ({quality.reason}): the humans stage will "
                 "fit bodies without E_structure")
    grid = replace(grid, quality=quality)
    grid.save(tmp / "density_grid.npz")
    store.put_file(keys.NERF_DENSITY_GRID, tmp / "density_grid.npz")
    written.append(keys.NERF_DENSITY_GRID)

    # Renders take their threads as training does (the free cores, at most max_threads): on a busy 2-core machine the
    # orbit ran 2.7-3.3x slower per frame on 2 threads than on 1.
    trainer = conf.trainer
    with torch_threads(trainer.threads, trainer.max_threads, trainer.threads_check_s) as governor:
        times = RenderTimes(threads=torch.get_num_threads())
        heldout = [n for n in names if n not in set(views)][: conf.heldout_renders]
        if heldout:
            raise_if_cancelled(ctx)
            ctx.progress(0.92, f"rendering {len(heldout)} held-out views")
            data = load_dataset(cameras, tmp / "frames", box, names=heldout, config=conf.data.model_copy(
                update={"use_masks": False}))
            t0 = time.perf_counter()
            render_views(model, data, tmp / "renders")
            times.heldout_seconds = time.perf_counter() - t0
            times.heldout_views, times.heldout_pixels = len(heldout), int(sum(h * w for h, w in data.sizes))
            written.extend(store.put_tree(keys.NERF_RENDERS_PREFIX.rstrip("/"), tmp / "renders"))
        if conf.video:
            raise_if_cancelled(ctx)

            def on_frame(done: int, total: int) -> None:
                ctx.progress(0.95 + 0.04 * done / total, f"orbit video: frame {done}/{total}")
                raise_if_cancelled(ctx)
                if governor is not None:
                    governor.check()

            t0 = time.perf_counter()
            render_orbit_video(model, cameras, tmp / "orbit.mp4", conf.video_frames, conf.video_width, on_frame=on_frame)
            times.orbit_seconds = time.perf_counter() - t0
            width = conf.video_width - conf.video_width % 2  # as render_orbit_video rounds it
            times.orbit_frames, times.orbit_size = conf.video_frames, (width, orbit_intrinsics(cameras, width)[1])
            store.put_file(keys.NERF_VIDEO, tmp / "orbit.mp4")
            written.append(keys.NERF_VIDEO)
    store.put_json(keys.NERF_TRAINING, training.model_copy(update={"renders": times}))  # render times beside training
    render_seconds = times.heldout_seconds + times.orbit_seconds
    if conf.mesh:
        try:
            surface = mesh_surface(grid)
            to_gltf = gltf_from_world(cameras)
            meshes = {keys.NERF_MESH: {}, keys.NERF_MESH_GLB_COLMAP: {"extras": viewer_mesh_extras(None)},
                      keys.NERF_MESH_GLB: {"world_to_file": to_gltf, "extras": viewer_mesh_extras(to_gltf)}}
            for key, how in meshes.items():
                store.put_file(key, write_mesh(tmp / Path(key).name, *surface, **how))
                written.append(key)
        except Sitcoms3dError as exc:
            ctx.warn(f"no scene mesh: {exc.message}")
    ctx.progress(1.0, f"trained {result.steps} steps, PSNR {result.final_psnr:.2f} dB")
    return NerfSummary(views=len(views), steps=result.steps, target_steps=conf.trainer.max_steps,
                       train_seconds=result.wall_time_s, final_psnr=result.final_psnr, stopped_by=result.stopped_by,
                       resumed_from_step=result.resumed_from_step, threads=result.extras.get("threads", []),
                       render_seconds=render_seconds, heldout_render_seconds=times.heldout_seconds,
                       orbit_seconds=times.orbit_seconds, grid_quality=quality,
                       depth_rays=0 if depth_rays is None else len(depth_rays), artifacts=sorted(written))



# Budgets in training steps, with a wall-time cap far above a quiet machine's time for them (a busy worker takes
# longer for the same set; only the cap cuts it short, with a job warning); quick is for trying an episode out,
# quality for a final set.
# "default" repeats NerfStageConfig's own nested defaults so that an override of another key of `data` or
# `trainer` keeps them (a nested dict replaces the whole default sub-model when validated).
PRESETS = {
    # quick's orbit is 80 px wide: a rendered pixel costs under half a trained ray (same field, same marcher), so
    # 12 frames of 160x90 (173k pixels) took a quarter of 1,000 steps x 256 rays; 80x44 keeps the orbit under a tenth.
    # The sparse depth loss stays opt-in ({"trainer": {"loss": {"depth_free_space_weight": 0.02,
    # "depth_surface_weight": 0.02}}}): on both generated demos it took the grid from 20 % and 62 % of the SfM points
    # hidden (seed 11 untrusted) to under 1 %, its median depth error from 2.7 % and 15.7 % to 1.1 % and 1.7 %, training
    # PSNR the same; but the human fitter on those grids placed people worse (seed 11, now trusted: monocular pelvis
    # 30 -> 54 cm; default demo: multi-shot pelvis 8.5 -> 13.6 cm).
    "quick": {"data": {"downscale": 8.0}, "grid_resolution": 64, "heldout_renders": 1, "video_frames": 12,
              "video_width": 80, "trainer": {"max_steps": 1000, "time_budget_s": 600.0}},
    "default": {"data": {"downscale": 4.0}, "trainer": {"max_steps": 5000, "time_budget_s": 3600.0}},
    "quality": {"data": {"downscale": 2.0}, "grid_resolution": 192,
                "trainer": {"max_steps": 20000, "time_budget_s": 14400.0}},
}

SPEC = StageSpec(
    name=Stage.NERF, config=NerfStageConfig, main=main,
    reads=(keys.CAMERAS, keys.FRAMES_INDEX, keys.FRAMES_PREFIX, keys.MASKS_PREFIX, keys.SPARSE_POINTS,
           keys.SFM_MODEL_TEXT, keys.NERF_CHECKPOINT),
    writes=(keys.NERF_VIEWS, keys.NERF_SCENE_BOX, keys.NERF_CHECKPOINT, keys.NERF_TRAINING, keys.NERF_DENSITY_GRID,
            keys.NERF_RENDERS_PREFIX, keys.NERF_VIDEO, keys.NERF_MESH, keys.NERF_MESH_GLB,
            keys.NERF_MESH_GLB_COLMAP),
    requires=(Stage.SFM,), presets=PRESETS,
)
