"""What an episode folder holds: readable images and videos, the optional `episode.json`, and what was skipped."""

from __future__ import annotations

import json
import os
from enum import Enum
from pathlib import Path, PurePosixPath

import cv2
from PIL import Image, UnidentifiedImageError
from pydantic import BaseModel, ValidationError

from services.ingest.config import IngestConfig
from shared.contracts.frames import EpisodeManifest, ManifestFrame
from shared.errors import ErrorCode, InputError, Sitcoms3dError
from shared.paths import check_path_text, resolves_inside

_MAX_NAMES_IN_MESSAGE = 20


class MediaKind(str, Enum):
    IMAGE = "image"
    VIDEO = "video"


class MediaFile(BaseModel):
    """A readable image or video. `name` is its path relative to the episode folder (posix)."""

    name: str
    path: Path
    kind: MediaKind
    size_bytes: int
    width: int
    height: int
    fps: float | None = None  # videos only
    frame_count: int | None = None  # videos: as the container says (decoding may find fewer)

    @property
    def stem(self) -> str:
        """The name without its extension, e.g. 'season1/ep01' for 'season1/ep01.mp4'."""
        return str(PurePosixPath(self.name).with_suffix(""))


class SkipReason(str, Enum):
    UNSUPPORTED = "unsupported"
    TOO_LARGE = "too_large"
    UNREADABLE = "unreadable"


class SkippedFile(BaseModel):
    name: str
    reason: SkipReason
    detail: str


class EpisodeScan(BaseModel):
    folder: Path
    media: list[MediaFile]  # sorted by name
    manifest: EpisodeManifest | None = None
    # manifest entries of images that exist and are readable, by image name
    manifest_frames: dict[str, ManifestFrame] = {}
    skipped: list[SkippedFile] = []
    warnings: list[str] = []

    @property
    def images(self) -> list[MediaFile]:
        return [m for m in self.media if m.kind == MediaKind.IMAGE]

    @property
    def videos(self) -> list[MediaFile]:
        return [m for m in self.media if m.kind == MediaKind.VIDEO]


def scan_episode(folder: Path, config: IngestConfig) -> EpisodeScan:
    """List, classify and check the media of an episode folder (recursively, in sorted order).

    Raises Sitcoms3dError with EMPTY_EPISODE (no files), UNSUPPORTED_TYPE (no image/video extension),
    FILE_TOO_LARGE (every candidate over its limit), NO_READABLE_MEDIA (nothing decodable), and
    InputError for a malformed manifest or a folder path no file system can hold. Skipped files and manifest
    problems become warnings.
    """
    check_path_text(str(folder), "episode folder")
    if not folder.is_dir():
        raise Sitcoms3dError(f"episode folder {folder} does not exist or is not a folder", ErrorCode.NOT_FOUND)
    warnings: list[str] = []
    manifest = read_manifest(folder / config.manifest_name)
    manifest_masks = {_clean_relative(f.mask) for f in manifest.frames if f.mask} if manifest else set()
    files, outside = list_files(folder)
    if outside:
        warnings.append(f"skipped {len(outside)} link(s) pointing outside the episode folder: {_list_names(outside)}")
    names = [n for n in files if n != config.manifest_name and n not in manifest_masks]
    if not names:
        if manifest is not None:
            raise Sitcoms3dError(f"episode folder {folder} holds only {config.manifest_name}, no image or video", ErrorCode.NO_READABLE_MEDIA)
        raise Sitcoms3dError(f"episode folder {folder} holds no files", ErrorCode.EMPTY_EPISODE)

    skipped: list[SkippedFile] = []
    candidates: list[tuple[str, MediaKind]] = []
    for name in names:
        kind = classify(name, config)
        if kind is None:
            skipped.append(SkippedFile(name=name, reason=SkipReason.UNSUPPORTED, detail=PurePosixPath(name).suffix or "no extension"))
        else:
            candidates.append((name, kind))
    unsupported = [s.name for s in skipped]
    if not candidates:
        raise Sitcoms3dError(
            f"no image or video in {folder}: supported are "
            f"{', '.join(config.image_extensions + config.video_extensions)}; found {_list_names(unsupported)}",
            ErrorCode.UNSUPPORTED_TYPE,
        )
    if unsupported:
        warnings.append(f"skipped {len(unsupported)} file(s) of unsupported type: {_list_names(unsupported)}")

    sized: list[tuple[str, MediaKind, int]] = []
    for name, kind in candidates:
        size = (folder / name).stat().st_size
        limit = config.max_image_bytes if kind == MediaKind.IMAGE else config.max_video_bytes
        if size > limit:
            detail = f"{size} bytes, over the {kind.value} limit of {limit} bytes"
            skipped.append(SkippedFile(name=name, reason=SkipReason.TOO_LARGE, detail=detail))
            warnings.append(f"skipped {name}: {detail}")
        else:
            sized.append((name, kind, size))
    if not sized:
        too_large = [s.name for s in skipped if s.reason == SkipReason.TOO_LARGE]
        raise Sitcoms3dError(f"every image/video is over its size limit: {_list_names(too_large)}", ErrorCode.FILE_TOO_LARGE)

    media: list[MediaFile] = []
    for name, kind, size in sized:
        probe = probe_image if kind == MediaKind.IMAGE else probe_video
        result = probe(folder / name, name, size)
        if isinstance(result, str):
            skipped.append(SkippedFile(name=name, reason=SkipReason.UNREADABLE, detail=result))
            warnings.append(f"skipped {name}: {result}")
        else:
            media.append(result)
    if not media:
        unreadable = [s.name for s in skipped if s.reason == SkipReason.UNREADABLE]
        raise Sitcoms3dError(f"no image or video could be read: {_list_names(unreadable)}", ErrorCode.NO_READABLE_MEDIA)

    manifest_frames = _match_manifest(manifest, folder, media, warnings, config.manifest_name) if manifest else {}
    return EpisodeScan(
        folder=folder, media=media, manifest=manifest, manifest_frames=manifest_frames, skipped=skipped, warnings=warnings
    )


def list_files(folder: Path) -> tuple[list[str], list[str]]:
    """Relative posix names of the regular files under `folder`, sorted, hidden files and folders left
    out; and, apart, the names of links that resolve outside the folder (never read)."""
    names, outside = [], []
    for root, dirs, files in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        for file in files:
            path = Path(root) / file
            if file.startswith(".") or not path.is_file():
                continue
            name = path.relative_to(folder).as_posix()
            if path.is_symlink() and not resolves_inside(path, folder):
                outside.append(name)
            else:
                names.append(name)
    return sorted(names), sorted(outside)


def classify(name: str, config: IngestConfig) -> MediaKind | None:
    suffix = PurePosixPath(name).suffix.lower()
    if suffix in config.image_suffixes():
        return MediaKind.IMAGE
    if suffix in config.video_suffixes():
        return MediaKind.VIDEO
    return None


def probe_image(path: Path, name: str, size: int) -> MediaFile | str:
    """The image's description, or why it cannot be used. Decodes it fully: catches truncated files."""
    try:
        with Image.open(path) as image:
            image.load()
            width, height = image.size
    except (UnidentifiedImageError, Image.DecompressionBombError, OSError, SyntaxError, ValueError) as exc:
        return f"not a readable image ({exc})"
    return MediaFile(name=name, path=path, kind=MediaKind.IMAGE, size_bytes=size, width=width, height=height)


def probe_video(path: Path, name: str, size: int) -> MediaFile | str:
    """The video's description, or why it cannot be used (it must open and decode a first frame)."""
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            return "not a readable video (could not be opened: corrupt, truncated or unknown codec)"
        ok, frame = capture.read()
        fps = capture.get(cv2.CAP_PROP_FPS)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    finally:
        capture.release()
    if not ok or frame is None:
        return "not a readable video (no frame could be decoded)"
    if not fps or fps <= 0 or fps > 1000:
        return f"not a readable video (frame rate {fps!r} unknown)"
    height, width = frame.shape[:2]
    return MediaFile(
        name=name, path=path, kind=MediaKind.VIDEO, size_bytes=size, width=width, height=height, fps=float(fps),
        frame_count=count if count > 0 else None,
    )


def read_manifest(path: Path) -> EpisodeManifest | None:
    """The parsed `episode.json`, None when absent; InputError saying what is wrong when malformed."""
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as exc:
        raise InputError(f"{path.name} is not UTF-8 text: {exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputError(f"{path.name} is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}") from exc
    try:
        manifest = EpisodeManifest.model_validate(data)
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in err['loc']) or '(top level)'}: {err['msg']}" for err in exc.errors()[:10]
        )
        raise InputError(f"{path.name} does not match the manifest schema: {problems}") from exc
    seen: set[str] = set()
    for i, frame in enumerate(manifest.frames):
        for field, value in (("image", frame.image), ("mask", frame.mask)):
            if value is not None:
                check_path_text(value, f"{path.name}: frames.{i}.{field}")
            if value is not None and _clean_relative(value) is None:
                raise InputError(f"{path.name}: frames.{i}.{field} {value!r} must be a relative path inside the episode folder")
        image = _clean_relative(frame.image)
        if image in seen:
            raise InputError(f"{path.name}: image {frame.image!r} is listed twice (frames.{i})")
        seen.add(image or "")
    return manifest


def _match_manifest(
    manifest: EpisodeManifest, folder: Path, media: list[MediaFile], warnings: list[str], manifest_name: str
) -> dict[str, ManifestFrame]:
    by_name = {m.name: m for m in media}
    matched: dict[str, ManifestFrame] = {}
    for frame in manifest.frames:
        name = _clean_relative(frame.image) or frame.image
        item = by_name.get(name)
        if item is None:
            exists = (folder / name).is_file()
            why = "is not a usable image (see the skipped files)" if exists else "does not exist"
            warnings.append(f"{manifest_name}: image {frame.image!r} {why}; entry ignored")
            continue
        if item.kind != MediaKind.IMAGE:
            warnings.append(f"{manifest_name}: {frame.image!r} is a video; manifest entries describe images, entry ignored")
            continue
        if frame.mask is not None:
            mask = _clean_relative(frame.mask) or frame.mask
            mask_path = folder / mask
            if not mask_path.is_file() or not resolves_inside(mask_path, folder):
                warnings.append(f"{manifest_name}: mask {frame.mask!r} of {name} does not exist in the folder; it will be computed")
                frame = frame.model_copy(update={"mask": None})
            else:
                frame = frame.model_copy(update={"mask": mask})
        matched[name] = frame.model_copy(update={"image": name})
    return matched


def _clean_relative(name: str | None) -> str | None:
    """A normalised relative posix path, or None when it is absolute or climbs out with '..'."""
    if name is None:
        return None
    path = PurePosixPath(name.replace("\\", "/"))
    if path.is_absolute() or ".." in path.parts or not path.parts:
        return None
    return "/".join(p for p in path.parts if p != ".") or None


def _list_names(names: list[str]) -> str:
    shown = ", ".join(names[:_MAX_NAMES_IN_MESSAGE])
    more = len(names) - _MAX_NAMES_IN_MESSAGE
    return shown + (f" and {more} more" if more > 0 else "")
