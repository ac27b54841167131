"""Ingest: an episode folder in, frames + person masks + the frame index (sitcoms3d.frames/v1) out."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from services.ingest.config import IngestConfig
from services.ingest.frames import IMREAD_FLAGS, WrittenFrame, sample_frames
from services.ingest.scan import EpisodeScan, MediaKind, scan_episode
from services.ingest.shots import Shot, detect_video_shots, image_shots, video_stems
from services.persons.masker import Masker, build_masker
from services.persons.recovery import FreshOnFailure, ModelFailure
from shared.concurrency import ModelPool, usable_cores
from shared.contracts.frames import FrameIndex, FrameRecord
from shared.errors import ErrorCode, Sitcoms3dError
from shared.stage_context import StageContext, raise_if_cancelled

# Share of the stage's progress each step ends at.
_SCANNED, _SHOTS_DONE, _FRAMES_DONE = 0.05, 0.45, 0.7
_DEFAULT_MASKERS = 2  # maskers where keypoints.workers is None (_maskers)


def mask_name_for(image_name: str) -> str:
    """Mask key of a frame: its name plus '.png' (COLMAP's mask naming; 'a.jpg' and 'a.png' stay distinct)."""
    return f"{image_name}.png"


class _Reporter:
    """Forwards warnings to the context and keeps them for the frame index."""

    def __init__(self, ctx: StageContext) -> None:
        self.ctx = ctx
        self.warnings: list[str] = []

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        self.ctx.warn(message)

    def progress(self, start: float, end: float, fraction: float, message: str) -> None:
        self.ctx.progress(start + (end - start) * min(max(fraction, 0.0), 1.0), message)


def ingest_episode(
    folder: Path, config: IngestConfig, frames_dir: Path, masks_dir: Path, ctx: StageContext
) -> FrameIndex:
    """Scan `folder`, cut its videos into shots, write the chosen frames to `frames_dir` and person
    masks to `masks_dir` (uint8 PNG, 255 = person), and return the frame index with every warning.

    Masks come from episode.json where it gives one, else from the configured masker; with masker
    "none" such frames get no mask. Raises the typed errors of `scan_episode`, NO_READABLE_MEDIA when
    no frame at all could be written, and Cancelled when the job is cancelled.
    """
    report = _Reporter(ctx)
    ctx.progress(0.0, f"scanning {folder.name}")
    scan = scan_episode(folder, config)
    for message in scan.warnings:
        report.warn(message)
    report.progress(0.0, _SCANNED, 1.0, f"found {len(scan.images)} image(s) and {len(scan.videos)} video(s)")
    raise_if_cancelled(ctx)

    shots = _detect_shots(scan, config, report)
    frames_dir.mkdir(parents=True, exist_ok=True)
    sources = max(len(scan.media), 1)
    started: set[str] = set()

    def check(source: str) -> None:
        raise_if_cancelled(ctx)
        if source not in started:
            started.add(source)
            report.progress(_SHOTS_DONE, _FRAMES_DONE, (len(started) - 1) / sources, f"extracting frames of {source}")

    written = sample_frames(scan, shots, config, frames_dir, video_stems(scan), check)
    for message in written.warnings:
        report.warn(message)
    if not written.frames:
        raise Sitcoms3dError(f"no frame could be extracted from {folder}", ErrorCode.NO_READABLE_MEDIA)

    records = _write_masks(scan, written.frames, config, frames_dir, masks_dir, report)
    ctx.progress(1.0, f"ingested {len(records)} frames from {len(shots)} shot(s)")
    return FrameIndex(frames=records, warnings=report.warnings)


def _detect_shots(scan: EpisodeScan, config: IngestConfig, report: _Reporter) -> list[Shot]:
    shots: list[Shot] = []
    stems = video_stems(scan)
    videos = scan.videos
    for i, video in enumerate(videos):
        raise_if_cancelled(report.ctx)
        start = _SCANNED + (_SHOTS_DONE - _SCANNED) * i / len(videos)
        end = _SCANNED + (_SHOTS_DONE - _SCANNED) * (i + 1) / len(videos)
        expected = video.frame_count or 0

        def on_chunk(decoded: int, start: float = start, end: float = end, name: str = video.name) -> None:
            raise_if_cancelled(report.ctx)
            report.progress(start, end, decoded / expected if expected else 0.0, f"finding shot cuts in {name}")

        try:
            found = detect_video_shots(video, config, stems[video.name], on_chunk)
        except Sitcoms3dError as exc:
            if exc.code != ErrorCode.NO_READABLE_MEDIA:
                raise
            report.warn(f"skipped {video.name}: {exc.message}")
            continue
        shots += found
        report.progress(start, end, 1.0, f"{video.name}: {len(found)} shot(s)")
    shots += image_shots(scan)
    return shots


def _write_masks(
    scan: EpisodeScan,
    frames: list[WrittenFrame],
    config: IngestConfig,
    frames_dir: Path,
    masks_dir: Path,
    report: _Reporter,
) -> list[FrameRecord]:
    masker_conf = config.masker_config()
    media = {m.name: m for m in scan.media}
    records = []
    # Each frame is masked on its own (PeopleMasker.mask): the frames go to a few maskers on as many threads (the
    # models release the GIL), and every warning is given in frame order. Demo episode: the same masks.
    workers = 1 if config.masker == "none" else max(1, min(_maskers(config), len(frames)))

    def build(_: int) -> FreshOnFailure[Masker]:
        return FreshOnFailure(lambda: build_masker(config.masker, masker_conf, config.keypoints))

    def masked(i: int) -> tuple[np.ndarray | None, int | None, list[str]]:
        frame, warnings = frames[i], []
        manifest_entry = scan.manifest_frames.get(frame.source) if frame.kind == MediaKind.IMAGE else None
        if manifest_entry is not None and manifest_entry.mask is not None:
            original = media[frame.source]
            mask = _load_user_mask(scan.folder / manifest_entry.mask, (original.height, original.width), frame,
                                   warnings.append)
            if mask is not None:
                return mask, 0, warnings
        if not maskers.models:
            return None, None, warnings
        image = cv2.imread(str(frames_dir / frame.image_name), IMREAD_FLAGS)
        if image is None:
            warnings.append(f"frame {frame.image_name} could not be read back for masking; it has no mask")
            return None, None, warnings
        with maskers.free() as masker:
            mask = _mask_frame(masker, cv2.cvtColor(image, cv2.COLOR_BGR2RGB), frame.image_name, warnings.append)
        return mask, masker_conf.dilation_for(image.shape[1], image.shape[0]), warnings

    with ModelPool(build, workers, 0 if config.masker == "none" else workers) as maskers, \
            maskers.ordered_map(masked, len(frames), lambda: raise_if_cancelled(report.ctx)) as done:
        for i, (mask, dilation, warnings) in enumerate(done):
            frame = frames[i]
            report.progress(_FRAMES_DONE, 1.0, i / len(frames), f"masked {frame.image_name}")
            for message in warnings:
                report.warn(message)
            mask_name = None
            if mask is not None:
                mask_name = mask_name_for(frame.image_name)
                target = masks_dir / mask_name
                target.parent.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(target), mask):
                    raise OSError(f"could not write mask {target}")
            records.append(
                FrameRecord(
                    image_name=frame.image_name, source=frame.source, time_s=frame.time_s, shot=frame.shot,
                    role=frame.role, width=frame.width, height=frame.height, mask_name=mask_name,
                    mask_dilation_px=dilation if mask is not None else None,
                )
            )
    return records


def _maskers(config: IngestConfig) -> int:
    """The ingest's maskers: `keypoints.workers` where set, else at most 2 (each holds a KeypointDetector and a
    PersonSegmenter, ~175 MB or more, and two decoded frames in flight): a many-core worker's ingest does not grow
    its memory with its cores."""
    return config.keypoints.workers or min(usable_cores(), _DEFAULT_MASKERS)


def _mask_frame(masker: FreshOnFailure[Masker], rgb: np.ndarray, image_name: str, warn: Callable[[str], None]
                ) -> np.ndarray | None:
    """The frame's person mask; a masker model failing on it is restarted and tried again, and failing twice
    leaves the frame unmasked (a warning: its features on people may enter SfM), not the stage failed."""
    def retried(reason: str) -> None:
        warn(f"frame {image_name}: the person masker failed ({reason}); retried on a fresh instance")

    try:
        return masker.call(lambda m: m.mask(rgb), on_retry=retried)
    except ModelFailure as exc:
        warn(f"frame {image_name}: the person masker failed twice ({exc}); the frame has no person mask")
        return None


def _load_user_mask(path: Path, original_shape: tuple[int, int], frame: WrittenFrame, warn: Callable[[str], None]
                    ) -> np.ndarray | None:
    """A manifest mask as uint8 0/255 at the written frame's size; None (with a warning) when unusable."""
    mask = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if mask is None:
        warn(f"mask {path.name} of {frame.source} cannot be read; computing one instead")
        return None
    if mask.shape[:2] != original_shape:
        warn(
            f"mask {path.name} is {mask.shape[1]}x{mask.shape[0]} but {frame.source} is "
            f"{original_shape[1]}x{original_shape[0]}; computing one instead"
        )
        return None
    if (mask.shape[0], mask.shape[1]) != (frame.height, frame.width):
        mask = cv2.resize(mask, (frame.width, frame.height), interpolation=cv2.INTER_NEAREST)
    return np.where(mask > 127, 255, 0).astype(np.uint8)
