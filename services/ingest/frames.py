"""Which frames of each shot the pipeline uses, and writing them out.

Per shot: its first and last frame (KEYFRAME: they go into structure-from-motion; a one-frame shot
gives one) and frames inside it every 1/sample_fps seconds from its start (SAMPLE). Image shots keep
every image: the first and last are keyframes, the ones between samples (a folder of stills is already
a selection).
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path, PurePosixPath

import cv2
import numpy as np
from pydantic import BaseModel, Field

from services.ingest.config import IngestConfig
from services.ingest.scan import EpisodeScan, MediaFile, MediaKind
from services.ingest.shots import Shot, video_stems
from shared.contracts.frames import FrameRole, release_names
from shared.errors import InputError

_CHECK_EVERY_FRAMES = 250  # decoded frames between two calls of the caller's check
IMREAD_FLAGS = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION  # pixels as stored, as SfM reads them


class PlannedFrame(BaseModel):
    image_name: str  # relative posix name under the frames folder
    source: str  # the image or video it comes from (name in the episode folder)
    kind: MediaKind
    frame_index: int | None = None  # videos: index of the decoded frame
    time_s: float | None = None
    shot: str
    role: FrameRole


class WrittenFrame(PlannedFrame):
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    resized: bool = False  # downscaled to max_long_side


class WriteResult(BaseModel):
    frames: list[WrittenFrame]
    warnings: list[str] = []


def video_frame_name(stem: str, shot: Shot, frame_index: int) -> str:
    return f"{stem}/s{shot.index:03d}_{frame_index:06d}.jpg"


def video_shot_frames(shot: Shot, sample_fps: float) -> list[tuple[int, FrameRole]]:
    """(frame index, role) of one video shot, in frame order."""
    picks = [(shot.start_frame, FrameRole.KEYFRAME)]
    if sample_fps > 0 and shot.fps:
        step = shot.fps / sample_fps
        k = 1
        while (index := shot.start_frame + int(round(k * step))) < shot.end_frame:
            picks.append((index, FrameRole.SAMPLE))
            k += 1
    if shot.end_frame != shot.start_frame:
        picks.append((shot.end_frame, FrameRole.KEYFRAME))
    return picks


def plan_frames(scan: EpisodeScan, shots: list[Shot], config: IngestConfig, stems: dict[str, str]) -> list[PlannedFrame]:
    """The frames to write, shot by shot in the order of `shots`. `stems`: video name -> unique stem."""
    times = {name: frame.time_s for name, frame in scan.manifest_frames.items()}
    plan: list[PlannedFrame] = []
    for shot in shots:
        if shot.kind == MediaKind.VIDEO:
            fps = shot.fps or 1.0
            for index, role in video_shot_frames(shot, config.sample_fps):
                plan.append(
                    PlannedFrame(
                        image_name=video_frame_name(stems[shot.source], shot, index), source=shot.source,
                        kind=MediaKind.VIDEO, frame_index=index, time_s=index / fps, shot=shot.id, role=role,
                    )
                )
            continue
        last = len(shot.images) - 1
        for i, name in enumerate(shot.images):
            role = FrameRole.KEYFRAME if i in (0, last) else FrameRole.SAMPLE
            plan.append(
                PlannedFrame(image_name=name, source=name, kind=MediaKind.IMAGE, time_s=times.get(name), shot=shot.id, role=role)
            )
    seen: set[str] = set()
    for frame in plan:
        if frame.image_name in seen:
            raise InputError(f"two frames would both be named {frame.image_name!r}: rename the image or the video")
        seen.add(frame.image_name)
    release_names(f.image_name for f in plan)  # a clash in the flat release names fails here, not after SfM
    return plan


def sample_frames(
    scan: EpisodeScan,
    shots: list[Shot],
    config: IngestConfig,
    frames_dir: Path,
    stems: dict[str, str] | None = None,
    check: Callable[[str], None] | None = None,
) -> WriteResult:
    """Plan the frames of every shot and write them under `frames_dir` (see the module docstring)."""
    stems = stems if stems is not None else video_stems(scan)
    return write_frames(scan, plan_frames(scan, shots, config, stems), config, frames_dir, check)


def write_frames(
    scan: EpisodeScan,
    plan: list[PlannedFrame],
    config: IngestConfig,
    frames_dir: Path,
    check: Callable[[str], None] | None = None,
) -> WriteResult:
    """Decode video frames to JPEG, copy images (re-encoded only when over max_long_side).

    `check(source)` is called before each file and during long decodes: it may raise to stop.
    A video that ends early (truncated) loses its later frames, with a warning.
    """
    media = {m.name: m for m in scan.media}
    written: dict[str, WrittenFrame] = {}
    warnings: list[str] = []
    by_source: dict[str, list[PlannedFrame]] = {}
    for frame in plan:
        by_source.setdefault(frame.source, []).append(frame)
    for source, frames in by_source.items():
        if check is not None:
            check(source)
        item = media[source]
        if item.kind == MediaKind.VIDEO:
            out, problems = _write_video_frames(item, frames, config, frames_dir, check)
        else:
            out, problems = _write_image(item, frames[0], config, frames_dir)
        warnings += problems
        for frame in out:
            written[frame.image_name] = frame
    # Keep the plan's (shot) order.
    return WriteResult(frames=[written[f.image_name] for f in plan if f.image_name in written], warnings=warnings)


def fit_long_side(image: np.ndarray, max_long_side: int) -> tuple[np.ndarray, bool]:
    height, width = image.shape[:2]
    scale = max_long_side / max(height, width)
    if scale >= 1.0:
        return image, False
    size = (max(1, int(round(width * scale))), max(1, int(round(height * scale))))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA), True


def _write_video_frames(
    video: MediaFile,
    frames: list[PlannedFrame],
    config: IngestConfig,
    frames_dir: Path,
    check: Callable[[str], None] | None,
) -> tuple[list[WrittenFrame], list[str]]:
    wanted = {f.frame_index: f for f in frames if f.frame_index is not None}
    if not wanted:
        return [], []
    last = max(wanted)
    out: list[WrittenFrame] = []
    capture = cv2.VideoCapture(str(video.path))
    try:
        # Sequential decoding: seeking is not frame-exact in every container, and a keyframe one
        # frame off would show the other side of a cut.
        for index in range(last + 1):
            if check is not None and index % _CHECK_EVERY_FRAMES == 0:
                check(video.name)
            frame = wanted.get(index)
            if frame is None:
                ok = capture.grab()
                image = None
            else:
                ok, image = capture.read()
            if not ok:
                lost = sorted(i for i in wanted if i >= index)
                return out, [f"{video.name} ended at frame {index}: {len(lost)} planned frame(s) from {lost[0]} on are missing"]
            if frame is None or image is None:
                continue
            image, resized = fit_long_side(image, config.max_long_side)
            target = frames_dir / frame.image_name
            target.parent.mkdir(parents=True, exist_ok=True)
            if not cv2.imwrite(str(target), image, [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality]):
                raise OSError(f"could not write frame {target}")
            height, width = image.shape[:2]
            out.append(WrittenFrame(**frame.model_dump(), width=width, height=height, resized=resized))
    finally:
        capture.release()
    return out, []


def _write_image(
    item: MediaFile, frame: PlannedFrame, config: IngestConfig, frames_dir: Path
) -> tuple[list[WrittenFrame], list[str]]:
    target = frames_dir / frame.image_name
    target.parent.mkdir(parents=True, exist_ok=True)
    if max(item.width, item.height) <= config.max_long_side:
        shutil.copyfile(item.path, target)
        return [WrittenFrame(**frame.model_dump(), width=item.width, height=item.height)], []
    image = cv2.imread(str(item.path), IMREAD_FLAGS)
    if image is None:
        return [], [f"skipped {item.name}: OpenCV could not decode it"]
    image, resized = fit_long_side(image, config.max_long_side)
    params = [cv2.IMWRITE_JPEG_QUALITY, config.jpeg_quality] if PurePosixPath(item.name).suffix.lower() in (".jpg", ".jpeg") else []
    if not cv2.imwrite(str(target), image, params):
        raise OSError(f"could not write frame {target}")
    height, width = image.shape[:2]
    return [WrittenFrame(**frame.model_dump(), width=width, height=height, resized=resized)], []
