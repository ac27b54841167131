"""Shots: runs of frames seen by one camera set-up. Cut detection on videos, manifest or per-image shots for images."""

from __future__ import annotations

from collections.abc import Callable

from pydantic import BaseModel, Field

from services.ingest.config import IngestConfig
from services.ingest.scan import EpisodeScan, MediaFile, MediaKind
from shared.errors import ErrorCode, Sitcoms3dError

_CHUNK_FRAMES = 500  # frames decoded between two progress/cancel checks


class Shot(BaseModel):
    """One shot.

    Videos: frames `start_frame`..`end_frame` (both inclusive) of `source`; `start_s` is the time of the
    first frame, `end_s` the time just after the last one ((end_frame + 1) / fps).
    Images: `images` are the member image names in order, `start_frame`/`end_frame` their positions 0..n-1.
    """

    id: str
    source: str  # the video's name, or "" for image shots
    kind: MediaKind
    index: int = Field(ge=0)  # position of the shot within its video (or among image shots)
    start_frame: int = Field(ge=0)
    end_frame: int = Field(ge=0)
    start_s: float | None = None
    end_s: float | None = None
    fps: float | None = None
    images: list[str] = []

    @property
    def frame_count(self) -> int:
        return self.end_frame - self.start_frame + 1


def video_shot_id(stem: str, index: int) -> str:
    return f"{stem}:s{index:03d}"


def video_stems(scan: EpisodeScan) -> dict[str, str]:
    """A unique stem per video name ('ep01' for 'ep01.mp4'; 'ep01_mkv' when 'ep01.mp4' exists too)."""
    videos = scan.videos
    counts: dict[str, int] = {}
    for video in videos:
        counts[video.stem] = counts.get(video.stem, 0) + 1
    return {
        v.name: v.stem if counts[v.stem] == 1 else f"{v.stem}_{v.path.suffix.lstrip('.').lower()}" for v in videos
    }


def detect_video_shots(
    video: MediaFile,
    config: IngestConfig,
    stem: str | None = None,
    on_chunk: Callable[[int], None] | None = None,
) -> list[Shot]:
    """Cut `video` into shots with PySceneDetect; a video without cuts is one shot.

    `on_chunk(frames_decoded)` is called every few hundred frames (report progress, or raise to stop).
    Raises Sitcoms3dError(NO_READABLE_MEDIA) when no frame decodes.
    """
    from scenedetect import AdaptiveDetector, ContentDetector, SceneManager, open_video  # heavy import

    stem = stem or video.stem
    if config.shot_detector == "adaptive":
        threshold = config.shot_threshold if config.shot_threshold is not None else 3.0
        detector = AdaptiveDetector(adaptive_threshold=threshold, min_scene_len=config.min_shot_frames)
    else:
        threshold = config.shot_threshold if config.shot_threshold is not None else 27.0
        detector = ContentDetector(threshold=threshold, min_scene_len=config.min_shot_frames)
    try:
        stream = open_video(str(video.path), backend="opencv")
    except Exception as exc:  # scenedetect raises its own VideoOpenFailure, or OSError
        raise Sitcoms3dError(f"cannot open video {video.name}: {exc}", ErrorCode.NO_READABLE_MEDIA) from exc
    manager = SceneManager()
    manager.add_detector(detector)
    decoded = 0
    while True:
        # In chunks, so a long episode can report progress and be cancelled between them.
        count = manager.detect_scenes(stream, end_time=decoded + _CHUNK_FRAMES)
        decoded += count
        if on_chunk is not None:
            on_chunk(decoded)
        if count < _CHUNK_FRAMES:
            break
    if decoded == 0:
        raise Sitcoms3dError(f"no frame of video {video.name} could be decoded", ErrorCode.NO_READABLE_MEDIA)
    fps = float(stream.frame_rate)
    spans = [(a.frame_num, b.frame_num - 1) for a, b in manager.get_scene_list(start_in_scene=True)]
    spans = [(a, min(b, decoded - 1)) for a, b in spans if a < decoded] or [(0, decoded - 1)]
    return [
        Shot(
            id=video_shot_id(stem, i), source=video.name, kind=MediaKind.VIDEO, index=i, start_frame=a, end_frame=b,
            start_s=a / fps, end_s=(b + 1) / fps, fps=fps,
        )
        for i, (a, b) in enumerate(spans)
    ]


def image_shots(scan: EpisodeScan) -> list[Shot]:
    """Shots of the episode's images.

    With a manifest, images sharing a `shot` id form one shot, in the manifest's order, shots ordered by
    first appearance. Every other image (no manifest, not listed, or listed without a shot) is a shot of
    its own, named by the image's relative path, in sorted name order after the manifest's shots.
    """
    groups: dict[str, list[str]] = {}
    times: dict[str, float | None] = {}
    for name, frame in scan.manifest_frames.items():
        if frame.shot is not None:
            groups.setdefault(frame.shot, []).append(name)
        times[name] = frame.time_s
    grouped = {n for members in groups.values() for n in members}
    for name in (m.name for m in scan.images if m.name not in grouped):
        key = name if name not in groups else f"image:{name}"  # a manifest shot may be named like a file
        groups[key] = [name]
    shots = []
    for i, (shot_id, members) in enumerate(groups.items()):
        member_times = [times.get(n) for n in members]
        start_s = member_times[0] if member_times[0] is not None else None
        end_s = member_times[-1] if member_times[-1] is not None else None
        shots.append(
            Shot(
                id=shot_id, source="", kind=MediaKind.IMAGE, index=i, start_frame=0, end_frame=len(members) - 1,
                start_s=start_s, end_s=end_s, images=members,
            )
        )
    return shots
