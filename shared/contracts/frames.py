"""The episode's frame index (schema sitcoms3d.frames/v1) and the user-supplied `episode.json` manifest."""

from __future__ import annotations

from collections.abc import Iterable
from enum import Enum
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from shared.errors import InputError
from shared.stage_contract import StrictModel

FRAMES_SCHEMA = "sitcoms3d.frames/v1"


class FrameRole(str, Enum):
    KEYFRAME = "keyframe"  # next to a shot boundary: goes into structure-from-motion
    SAMPLE = "sample"  # inside a shot: registered to the model afterwards


class FrameRecord(StrictModel):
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


class FrameIndex(StrictModel):
    """frames.json, written by the ingest stage only (fields have only been added, with defaults, so a stored index
    of an earlier version still reads)."""

    schema_: Literal["sitcoms3d.frames/v1"] = Field(FRAMES_SCHEMA, alias="schema")
    frames: list[FrameRecord]
    warnings: list[str] = Field(default_factory=list)

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


def release_image_name(image_name: str) -> str:
    """A frame's name in the release: a file of its one flat `images/` folder, as its loader lists that folder and
    looks each entry up in the COLMAP model (sitcoms3D/nerf/datasets/sitcom3D.py, get_image_paths). Our `images/`
    prefix is dropped and sub-folders (a video's frames) are joined with '__'."""
    return image_name.removeprefix("images/").replace("/", "__")


def release_names(image_names: Iterable[str]) -> dict[str, str]:
    """Each frame's release name; InputError naming both frames where two would share one (`a/b__c.jpg` and
    `a__b/c.jpg`). Checked at ingest and at the SfM stage's start, so it never fails after a reconstruction."""
    names: dict[str, str] = {}
    seen: dict[str, str] = {}
    for ours in image_names:
        theirs = names[ours] = release_image_name(ours)
        if theirs in seen and seen[theirs] != ours:
            raise InputError(f"frames {seen[theirs]!r} and {ours!r} would both be {theirs!r} in the sitcoms3D "
                             "release layout: rename one")
        seen[theirs] = ours
    return names


class ManifestFrame(BaseModel):
    image: str
    shot: str | None = None
    time_s: float | None = None
    mask: str | None = None  # optional user-supplied person mask (255 = person)


class EpisodeManifest(BaseModel):
    """`episode.json` in an episode folder: shot ids and times for a folder of images."""

    frames: list[ManifestFrame]
