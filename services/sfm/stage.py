"""The SfM stage: the ingested frames and person masks → calibrated cameras. Knows nothing of Celery or HTTP.

`main(conf, run)` reads frames.json, frames/ and masks/ from the run's store (the ingest stage wrote them) and,
where the store holds `known_cameras.json` (supplied by the user), turns those into cameras.json instead of
reconstructing. Every artifact goes through the store (keys in shared.contracts.artifacts).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from services.sfm.colmap import ColmapJob, ColmapResult
from services.sfm.config import SfmConfig
from services.sfm.export import (cameras_from_result, instant_ngp_transforms, nerfstudio_points, nerfstudio_transforms,
                                 release_colmap_model, sitcoms3d_release, write_release_images)
from services.sfm.isolated import run_isolated
from services.sfm.ply import point_ply_bytes, read_ply_vertices
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile, CameraFrame
from shared.contracts.frames import FrameIndex, FrameRole, release_names
from shared.contracts.jobs import Stage
from shared.contracts.sfm import SfmSummary
from shared.errors import InputError, MissingArtifact
from shared.stage_context import ScaledContext, StageContext, raise_if_cancelled
from shared.stage_contract import StageRun, StageSpec
from shared.store.base import ObjectStore


def keep_mask(person: np.ndarray) -> np.ndarray:
    """Our masks are 255 on people; COLMAP and nerfstudio want 0 where a pixel is to be ignored, 255 elsewhere."""
    return np.where(person > 127, 0, 255).astype(np.uint8)


def write_colmap_masks(index: FrameIndex, masks_dir: Path, out_dir: Path) -> Path | None:
    """COLMAP drops keypoints where its mask is 0: `<image_name>.png` for every frame, all kept (255) where a frame
    has no person mask (COLMAP reads a missing mask file as "drop every keypoint"). None where no frame has one."""
    if not any(rec.mask_name for rec in index.frames):
        return None
    for rec in index.frames:
        person = cv2.imread(str(masks_dir / rec.mask_name), cv2.IMREAD_GRAYSCALE) if rec.mask_name else None
        keep = keep_mask(person) if person is not None else np.full((rec.height, rec.width), 255, np.uint8)
        dest = out_dir / f"{rec.image_name}.png"
        dest.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dest), keep)
    return out_dir


def write_nerfstudio_masks(index: FrameIndex, cameras: CamerasFile, masks_dir: Path, out_dir: Path) -> bool:
    """`<image_name>.png` in nerfstudio's polarity for every registered frame (all-keep where a frame has no
    person mask: nerfstudio wants a mask on every frame or none). False, writing nothing, where no frame has one."""
    by_name = {rec.image_name: rec for rec in index.frames}
    reg = cameras.registered()
    person = {f.image_name: cv2.imread(str(masks_dir / by_name[f.image_name].mask_name), cv2.IMREAD_GRAYSCALE)
              for f in reg if f.image_name in by_name and by_name[f.image_name].mask_name}
    if not any(m is not None for m in person.values()):
        return False
    for f in reg:
        mask = person.get(f.image_name)
        keep = keep_mask(mask) if mask is not None else np.full((f.height, f.width), 255, np.uint8)
        dest = out_dir / f"{f.image_name}.png"
        dest.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dest), keep)
    return True


def write_exports(store: ObjectStore, index: FrameIndex, cameras: CamerasFile, points: np.ndarray,
                  colors: np.ndarray | None, frames_dir: Path, masks_dir: Path, tmp: Path) -> list[str]:
    """exports/: nerfstudio (transforms, masks, sparse points), instant-ngp, the sitcoms3D release form (cameras,
    COLMAP model, images/ and segmentations/ for the release's loaders, images_4/ and segmentations_4/ for
    nerfstudio's Sitcoms3D parser)."""
    if not masks_dir.is_dir() and any(f.mask_name for f in index.frames):
        store.get_tree(keys.MASKS_PREFIX.rstrip("/"), masks_dir)
    ns_masks = tmp / "nerfstudio_masks"
    with_masks = write_nerfstudio_masks(index, cameras, masks_dir, ns_masks)
    written = store.put_tree(keys.EXPORT_NERFSTUDIO_MASKS.rstrip("/"), ns_masks) if with_masks else []
    if len(points):
        store.put_bytes(keys.EXPORT_NERFSTUDIO_POINTS, point_ply_bytes(nerfstudio_points(points), colors))
        written.append(keys.EXPORT_NERFSTUDIO_POINTS)
    store.put_json(keys.EXPORT_NERFSTUDIO, nerfstudio_transforms(cameras, with_masks, with_points=len(points) > 0))
    store.put_json(keys.EXPORT_INSTANT_NGP, instant_ngp_transforms(cameras))
    store.put_json(keys.EXPORT_SITCOMS3D, sitcoms3d_release(cameras, points))
    if not frames_dir.is_dir():
        for f in cameras.registered():
            store.get_file(keys.FRAMES_PREFIX + f.image_name, frames_dir / f.image_name)
    release = write_release_images(cameras, {f.image_name: f.mask_name for f in index.frames}, frames_dir, masks_dir,
                                   tmp / "release_images")
    written += store.put_tree(keys.EXPORT_SITCOMS3D.rsplit("/", 1)[0], release)
    return written + [keys.EXPORT_NERFSTUDIO, keys.EXPORT_INSTANT_NGP, keys.EXPORT_SITCOMS3D]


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


def _upload_model(store: ObjectStore, result: ColmapResult) -> list[str]:
    written = store.put_tree(keys.SFM_MODEL_BINARY.rstrip("/"), result.model_dir)
    written += store.put_tree(keys.SFM_MODEL_TEXT.rstrip("/"), result.text_dir)
    store.put_file(keys.SPARSE_POINTS, result.points_ply)
    return written + [keys.SPARSE_POINTS]


def _drop_reconstruction(store: ObjectStore) -> None:
    """An earlier reconstruction's model and points live in its own world, not the known cameras': the NeRF's depth
    rays and the humans stage's support surfaces would read them as this one's."""
    for prefix in (keys.SFM_MODEL_BINARY, keys.SFM_MODEL_TEXT, keys.EXPORT_SITCOMS3D_COLMAP):
        store.delete_prefix(prefix)
    for key in (keys.SPARSE_POINTS, keys.EXPORT_NERFSTUDIO_POINTS):
        store.delete(key)


def load_frame_index(store: ObjectStore) -> FrameIndex:
    if not store.exists(keys.FRAMES_INDEX):
        raise MissingArtifact("the SfM stage needs frames.json: run the ingest stage first")
    return store.get_model(keys.FRAMES_INDEX, FrameIndex)


def main(conf: SfmConfig, run: StageRun) -> SfmSummary:
    store, ctx, tmp = run.store, run.ctx, run.work_dir
    index = load_frame_index(store)
    release_names(f.image_name for f in index.frames)  # an index of an earlier ingest: refused before the work
    known = store.get_model(keys.KNOWN_CAMERAS, CamerasFile) if store.exists(keys.KNOWN_CAMERAS) else None
    written: list[str] = []
    result: ColmapResult | None = None
    if known is not None:
        cameras = align_known_cameras(known, index, ctx)
        points, colors = np.zeros((0, 3)), None
        _drop_reconstruction(store)
    else:
        keyframes = [f.image_name for f in index.frames if f.role == FrameRole.KEYFRAME]
        samples = [f.image_name for f in index.frames if f.role == FrameRole.SAMPLE]
        if len(keyframes) < 2:
            raise InputError(f"structure-from-motion needs at least 2 keyframes, the episode gave {len(keyframes)}")
        ctx.progress(0.0, f"fetching {len(index.frames)} frames and masks")
        frames_dir, masks_dir = tmp / "frames", tmp / "masks"
        store.get_tree(keys.FRAMES_PREFIX.rstrip("/"), frames_dir)
        if conf.use_masks:
            store.get_tree(keys.MASKS_PREFIX.rstrip("/"), masks_dir)
        raise_if_cancelled(ctx)
        mask_dir = write_colmap_masks(index, masks_dir, tmp / "colmap_masks") if conf.use_masks else None
        job = ColmapJob(image_dir=frames_dir, mask_dir=mask_dir, keyframes=keyframes, samples=samples,
                        work_dir=tmp / "colmap", config=conf)
        result = run_isolated(job, ScaledContext(ctx, 0.1, 0.92))
        cameras = cameras_from_result(result, index)
        written += _upload_model(store, result)
        points, colors = read_ply_vertices(result.points_ply)

    raise_if_cancelled(ctx)
    ctx.progress(0.95, "writing cameras and exports")
    unregistered = [f.image_name for f in cameras.frames if not f.registered]
    for name in unregistered:
        ctx.warn(f"frame {name} could not be registered")
    registered = cameras.registered()
    if len(registered) >= 1:
        written += write_exports(store, index, cameras, points, colors, tmp / "frames", tmp / "masks", tmp)
        if result is not None:
            release_model = release_colmap_model(result.model_dir, tmp / "release_colmap")
            written += store.put_tree(keys.EXPORT_SITCOMS3D_COLMAP.rstrip("/"), release_model)
    summary = SfmSummary(
        frames=len(index.frames), keyframes=sum(f.role == FrameRole.KEYFRAME for f in index.frames),
        registered=len(registered), unregistered=unregistered, points3d=len(points),
        mean_reprojection_error_px=result.mean_reprojection_error_px if result else None,
        matching_strategy=result.matching_strategy if result else None,
        used_known_cameras=known is not None, timings_s=result.timings_s if result else {},
        artifacts=[],
    )
    store.put_json(keys.SFM_REPORT, summary)
    # cameras.json last: its presence means the stage finished.
    store.put_bytes(keys.CAMERAS, cameras.to_json().encode())
    summary.artifacts = sorted(written + [keys.SFM_REPORT, keys.CAMERAS])
    return summary


PRESETS = {
    "quick": {"max_image_size": 1024, "max_num_features": 4096},
    "default": {},
    "quality": {"max_image_size": 3200, "max_num_features": 16384},
}

SPEC = StageSpec(
    name=Stage.SFM, config=SfmConfig, main=main,
    reads=(keys.FRAMES_INDEX, keys.FRAMES_PREFIX, keys.MASKS_PREFIX, keys.KNOWN_CAMERAS),
    writes=(keys.SFM_MODEL_BINARY, keys.SFM_MODEL_TEXT, keys.SPARSE_POINTS, keys.EXPORT_NERFSTUDIO,
            keys.EXPORT_NERFSTUDIO_MASKS, keys.EXPORT_NERFSTUDIO_POINTS, keys.EXPORT_INSTANT_NGP,
            keys.EXPORT_SITCOMS3D, keys.EXPORT_SITCOMS3D_COLMAP, keys.EXPORT_SITCOMS3D_FULL_IMAGES,
            keys.EXPORT_SITCOMS3D_FULL_SEGMENTATIONS, keys.EXPORT_SITCOMS3D_IMAGES, keys.EXPORT_SITCOMS3D_SEGMENTATIONS,
            keys.EXPORT_SITCOMS3D_CLASSES, keys.SFM_REPORT, keys.CAMERAS),
    requires=(Stage.INGEST,), done_key=keys.CAMERAS, presets=PRESETS,
)
