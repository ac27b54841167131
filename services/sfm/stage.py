"""The SfM stage: episode folder → frames, person masks, calibrated cameras. Knows nothing of Celery or HTTP.

`main(conf, inputs, outputs, ctx)`: reads the episode from a local folder, writes every artifact through the
object store `outputs` (keys in shared.contracts.artifacts), reports through `ctx`.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import cv2
import numpy as np
from pydantic import BaseModel

from services.ingest.config import IngestConfig
from services.ingest.run import ingest_episode
from services.sfm.colmap import ColmapJob, ColmapResult
from services.sfm.config import SfmConfig
from services.sfm.export import cameras_from_result, nerfstudio_transforms, sitcoms3d_release
from services.sfm.isolated import run_isolated
from services.sfm.ply import read_ply_points
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile, CameraFrame
from shared.contracts.frames import FrameIndex, FrameRole
from shared.errors import InputError
from shared.stage_context import ScaledContext, StageContext, raise_if_cancelled
from shared.store.base import ObjectStore


class SfmStageConfig(BaseModel):
    ingest: IngestConfig = IngestConfig()
    sfm: SfmConfig = SfmConfig()


class SfmInputs(BaseModel):
    episode_dir: Path
    known_cameras: CamerasFile | None = None


class SfmSummary(BaseModel):
    frames: int
    keyframes: int
    registered: int
    unregistered: list[str]
    points3d: int
    mean_reprojection_error_px: float | None
    matching_strategy: str | None
    used_known_cameras: bool
    timings_s: dict[str, float] = {}
    artifacts: list[str]


def write_colmap_masks(index: FrameIndex, masks_dir: Path, out_dir: Path) -> Path:
    """COLMAP drops keypoints where its mask is 0: ours are 255 on people, so invert them."""
    for rec in index.frames:
        if rec.mask_name is None:
            continue
        person = cv2.imread(str(masks_dir / rec.mask_name), cv2.IMREAD_GRAYSCALE)
        if person is None:
            continue
        dest = out_dir / f"{rec.image_name}.png"
        dest.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dest), np.where(person > 127, 0, 255).astype(np.uint8))
    return out_dir


def align_known_cameras(known: CamerasFile, index: FrameIndex, ctx: StageContext) -> CamerasFile:
    by_name = known.by_name()
    unknown = sorted(set(by_name) - {f.image_name for f in index.frames})
    if len(unknown) == len(by_name):
        raise InputError("none of the supplied cameras names a frame of this episode "
                         f"(first supplied: {unknown[:3]}, first frames: {[f.image_name for f in index.frames[:3]]})")
    frames = []
    for rec in index.frames:
        cam = by_name.get(rec.image_name)
        if cam is None or not cam.registered:
            ctx.warn(f"no camera supplied for frame {rec.image_name}")
            frames.append(CameraFrame(image_name=rec.image_name, width=rec.width, height=rec.height,
                                      shot=rec.shot, time_s=rec.time_s))
            continue
        frames.append(cam.model_copy(update={"width": rec.width, "height": rec.height,
                                             "shot": cam.shot or rec.shot, "time_s": cam.time_s or rec.time_s}))
    return CamerasFile(frames=frames)


def _upload_model(outputs: ObjectStore, result: ColmapResult) -> list[str]:
    written = outputs.put_tree(keys.SFM_MODEL_BINARY.rstrip("/"), result.model_dir)
    written += outputs.put_tree(keys.SFM_MODEL_TEXT.rstrip("/"), result.text_dir)
    outputs.put_file(keys.SPARSE_POINTS, result.points_ply)
    return written + [keys.SPARSE_POINTS]


def main(conf: SfmStageConfig, inputs: SfmInputs, outputs: ObjectStore, ctx: StageContext,
         work_dir: Path | None = None) -> SfmSummary:
    with tempfile.TemporaryDirectory(prefix="sitcoms3d-sfm-", dir=work_dir) as tmp:
        return _run(conf, inputs, outputs, ctx, Path(tmp))


def _run(conf: SfmStageConfig, inputs: SfmInputs, outputs: ObjectStore, ctx: StageContext, tmp: Path) -> SfmSummary:
    frames_dir, masks_dir = tmp / "frames", tmp / "masks"
    index = ingest_episode(inputs.episode_dir, conf.ingest, frames_dir, masks_dir, ScaledContext(ctx, 0.0, 0.2))
    raise_if_cancelled(ctx)
    ctx.progress(0.2, f"storing {len(index.frames)} frames and masks")
    written = outputs.put_tree(keys.FRAMES_PREFIX.rstrip("/"), frames_dir)
    written += outputs.put_tree(keys.MASKS_PREFIX.rstrip("/"), masks_dir)
    outputs.put_json(keys.FRAMES_INDEX, index)
    written.append(keys.FRAMES_INDEX)

    result: ColmapResult | None = None
    if inputs.known_cameras is not None:
        cameras = align_known_cameras(inputs.known_cameras, index, ctx)
        points = np.zeros((0, 3))
    else:
        keyframes = [f.image_name for f in index.frames if f.role == FrameRole.KEYFRAME]
        samples = [f.image_name for f in index.frames if f.role == FrameRole.SAMPLE]
        if len(keyframes) < 2:
            raise InputError(f"structure-from-motion needs at least 2 keyframes, the episode gave {len(keyframes)}")
        mask_dir = write_colmap_masks(index, masks_dir, tmp / "colmap_masks") if conf.sfm.use_masks else None
        job = ColmapJob(image_dir=frames_dir, mask_dir=mask_dir, keyframes=keyframes, samples=samples,
                        work_dir=tmp / "colmap", config=conf.sfm)
        result = run_isolated(job, ScaledContext(ctx, 0.25, 0.92))
        cameras = cameras_from_result(result, index)
        written += _upload_model(outputs, result)
        points = read_ply_points(result.points_ply)

    raise_if_cancelled(ctx)
    ctx.progress(0.95, "writing cameras and exports")
    unregistered = [f.image_name for f in cameras.frames if not f.registered]
    for name in unregistered:
        ctx.warn(f"frame {name} could not be registered")
    registered = cameras.registered()
    if len(registered) >= 1:
        outputs.put_json(keys.EXPORT_NERFSTUDIO, nerfstudio_transforms(cameras))
        outputs.put_json(keys.EXPORT_SITCOMS3D, sitcoms3d_release(cameras, points))
        written += [keys.EXPORT_NERFSTUDIO, keys.EXPORT_SITCOMS3D]
    summary = SfmSummary(
        frames=len(index.frames), keyframes=sum(f.role == FrameRole.KEYFRAME for f in index.frames),
        registered=len(registered), unregistered=unregistered, points3d=len(points),
        mean_reprojection_error_px=result.mean_reprojection_error_px if result else None,
        matching_strategy=result.matching_strategy if result else None,
        used_known_cameras=inputs.known_cameras is not None, timings_s=result.timings_s if result else {},
        artifacts=[],
    )
    outputs.put_json(keys.SFM_REPORT, summary)
    # cameras.json last: its presence means the stage finished.
    outputs.put_bytes(keys.CAMERAS, cameras.to_json().encode())
    summary.artifacts = sorted(written + [keys.SFM_REPORT, keys.CAMERAS])
    return summary
