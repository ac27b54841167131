"""The NeRF stage: registered frames + cameras → NeRF-W of the static set, its density grid, renders, an orbit
video, a mesh.

`main(conf, outputs, ctx)` reads the SfM artifacts from the episode's store view and writes its own there.
Training checkpoints go to the store as they are written, so a re-delivered or restarted task resumes.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from pydantic import BaseModel, Field

from services.nerf.data import DataConfig, load_dataset
from services.nerf.export import density_grid, mesh_surface, render_orbit_video, render_views, write_mesh
from services.nerf.scene_box import SceneBox, SceneBoxConfig
from services.nerf.trainer import TrainerConfig, load_model, train
from services.nerf.views import ViewSelectionConfig, count_mask_pixels, select_views
from services.sfm.ply import read_ply_points
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.frames import FrameIndex
from shared.contracts.scene import NerfTraining, SelectedViews
from shared.errors import InputError, MissingArtifact, Sitcoms3dError
from shared.stage_context import ScaledContext, StageContext, raise_if_cancelled
from shared.store.base import ObjectStore


class NerfStageConfig(BaseModel):
    views: ViewSelectionConfig = ViewSelectionConfig()
    data: DataConfig = DataConfig(downscale=4.0)
    scene_box: SceneBoxConfig = SceneBoxConfig()
    trainer: TrainerConfig = TrainerConfig(time_budget_s=600.0)
    grid_resolution: int = Field(128, ge=2)
    heldout_renders: int = Field(4, ge=0)  # registered frames not trained on, rendered for a look
    mesh: bool = True
    video: bool = True  # orbit video of the set (nerf/orbit.mp4)
    video_frames: int = Field(48, ge=2)
    video_width: int = Field(320, ge=16)  # pixels; height from the median camera's aspect
    checkpoint_sync_s: float = Field(60.0, ge=0.0)  # upload a new local checkpoint at most this often


class NerfSummary(BaseModel):
    views: int
    steps: int
    train_seconds: float
    final_psnr: float
    stopped_by: str
    resumed_from_step: int
    artifacts: list[str]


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


def _fetch_inputs(outputs: ObjectStore, tmp: Path) -> tuple[CamerasFile, dict[str, str | None], np.ndarray | None]:
    if not outputs.exists(keys.CAMERAS):
        raise MissingArtifact("the NeRF stage needs cameras.json: run the sfm stage first (or supply cameras)")
    cameras = outputs.get_model(keys.CAMERAS, CamerasFile)
    if len(cameras.registered()) < 2:
        raise InputError(f"the NeRF stage needs at least 2 registered frames, cameras.json has "
                         f"{len(cameras.registered())}")
    index = outputs.get_model(keys.FRAMES_INDEX, FrameIndex) if outputs.exists(keys.FRAMES_INDEX) else None
    mask_names = {f.image_name: f.mask_name for f in index.frames} if index else {}
    for f in cameras.registered():
        outputs.get_file(keys.FRAMES_PREFIX + f.image_name, tmp / "frames" / f.image_name)
        mask = mask_names.get(f.image_name)
        if mask and outputs.exists(keys.MASKS_PREFIX + mask):
            outputs.get_file(keys.MASKS_PREFIX + mask, tmp / "masks" / mask)
    points = None
    if outputs.exists(keys.SPARSE_POINTS):
        outputs.get_file(keys.SPARSE_POINTS, tmp / "points3d.ply")
        points = read_ply_points(tmp / "points3d.ply")
    return cameras, mask_names, points


def main(conf: NerfStageConfig, outputs: ObjectStore, ctx: StageContext, work_dir: Path | None = None
         ) -> NerfSummary:
    with tempfile.TemporaryDirectory(prefix="sitcoms3d-nerf-", dir=work_dir) as tmp:
        return _run(conf, outputs, ctx, Path(tmp))


def _run(conf: NerfStageConfig, outputs: ObjectStore, ctx: StageContext, tmp: Path) -> NerfSummary:
    ctx.progress(0.0, "fetching frames and cameras")
    cameras, mask_names, points = _fetch_inputs(outputs, tmp)
    registered = cameras.registered()
    names = [f.image_name for f in registered]
    mask_pixels = count_mask_pixels(tmp / "masks", names, mask_names)
    views = select_views(cameras, mask_pixels, conf.views)
    outputs.put_json(keys.NERF_VIEWS, SelectedViews(views=views, person_pixels={n: mask_pixels[n] for n in views}))
    centres = np.array([f.c2w()[:3, 3] for f in registered])
    box = SceneBox.from_points(points, centres, conf.scene_box)
    outputs.put_bytes(keys.NERF_SCENE_BOX, box.to_json().encode())
    raise_if_cancelled(ctx)

    ctx.progress(0.03, f"loading {len(views)} training views")
    dataset = load_dataset(cameras, tmp / "frames", box, names=views, mask_dir=tmp / "masks",
                           mask_names=mask_names, config=conf.data)
    checkpoint = tmp / "checkpoint.pt"
    if outputs.exists(keys.NERF_CHECKPOINT):
        outputs.get_file(keys.NERF_CHECKPOINT, checkpoint)
    sync = CheckpointSync(ctx, checkpoint, outputs, conf.checkpoint_sync_s)
    try:
        result = train(conf.trainer, dataset, ScaledContext(sync, 0.05, 0.85), checkpoint)
    finally:
        sync.sync(force=True)  # a cancelled or failed run keeps what it learnt
    written = [keys.NERF_VIEWS, keys.NERF_SCENE_BOX, keys.NERF_CHECKPOINT]
    outputs.put_json(keys.NERF_TRAINING, NerfTraining(
        steps=result.steps, train_seconds=result.wall_time_s, final_psnr=result.final_psnr,
        final_loss=result.final_loss, stopped_by=result.stopped_by, resumed_from_step=result.resumed_from_step,
        curve=result.curve))
    written.append(keys.NERF_TRAINING)

    raise_if_cancelled(ctx)
    ctx.progress(0.87, f"density grid {conf.grid_resolution}^3")
    model, _ = load_model(checkpoint, conf.trainer.device)
    grid = density_grid(model, conf.grid_resolution)
    grid.save(tmp / "density_grid.npz")
    outputs.put_file(keys.NERF_DENSITY_GRID, tmp / "density_grid.npz")
    written.append(keys.NERF_DENSITY_GRID)

    heldout = [n for n in names if n not in set(views)][: conf.heldout_renders]
    if heldout:
        raise_if_cancelled(ctx)
        ctx.progress(0.92, f"rendering {len(heldout)} held-out views")
        data = load_dataset(cameras, tmp / "frames", box, names=heldout, config=conf.data.model_copy(
            update={"use_masks": False}))
        render_views(model, data, tmp / "renders")
        written += outputs.put_tree(keys.NERF_RENDERS_PREFIX.rstrip("/"), tmp / "renders")
    if conf.video:
        raise_if_cancelled(ctx)

        def on_frame(done: int, total: int) -> None:
            ctx.progress(0.95 + 0.04 * done / total, f"orbit video: frame {done}/{total}")
            raise_if_cancelled(ctx)

        render_orbit_video(model, cameras, tmp / "orbit.mp4", conf.video_frames, conf.video_width, on_frame=on_frame)
        outputs.put_file(keys.NERF_VIDEO, tmp / "orbit.mp4")
        written.append(keys.NERF_VIDEO)
    if conf.mesh:
        try:
            surface = mesh_surface(grid)
            for key in (keys.NERF_MESH, keys.NERF_MESH_GLB):
                outputs.put_file(key, write_mesh(tmp / Path(key).name, *surface))
                written.append(key)
        except Sitcoms3dError as exc:
            ctx.warn(f"no scene mesh: {exc.message}")
    ctx.progress(1.0, f"trained {result.steps} steps, PSNR {result.final_psnr:.2f} dB")
    return NerfSummary(views=len(views), steps=result.steps, train_seconds=result.wall_time_s,
                       final_psnr=result.final_psnr, stopped_by=result.stopped_by,
                       resumed_from_step=result.resumed_from_step, artifacts=sorted(written))

