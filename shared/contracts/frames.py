"""The episode's frame index (schema sitcoms3d.frames/v1) and the user-supplied `episode.json` manifest."""

from __future__ import annotations

from enum import Enum
from typing import Literal

from pydantic import BaseModel, Field

FRAMES_SCHEMA = "sitcoms3d.frames/v1"


class FrameRole(str, Enum):
    KEYFRAME = "keyframe"  # next to a shot boundary: goes into structure-from-motion
    SAMPLE = "sample"  # inside a shot: registered to the model afterwards


class FrameRecord(BaseModel):
    """One frame the pipeline works on. `image_name` is its key under `frames/` in the store."""

    image_name: str
    source: str  # file in the episode folder it came from (the image itself, or the video)
    time_s: float | None = None
    shot: str | None = None
    role: FrameRole = FrameRole.KEYFRAME
    width: int = Field(gt=0)
    height: int = Field(gt=0)
    mask_name: str | None = None  # key under `masks/`: uint8 PNG, 255 where a person is
    mask_dilation_px: int | None = Field(None, ge=0)  # how far the mask was grown past the people (None: unknown)


class FrameIndex(BaseModel):
    schema_: Literal["sitcoms3d.frames/v1"] = Field(FRAMES_SCHEMA, alias="schema")
    frames: list[FrameRecord]
    warnings: list[str] = []

    model_config = {"populate_by_name": True}


class ManifestFrame(BaseModel):
    image: str
    shot: str | None = None
    time_s: float | None = None
    mask: str | None = None  # optional user-supplied person mask (255 = person)


class EpisodeManifest(BaseModel):
    """`episode.json` in an episode folder: shot ids and times for a folder of images."""

    frames: list[ManifestFrame]
