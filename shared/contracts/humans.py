"""The humans stage's documents: `humans/humans.json`, `humans/reid.json`, `humans/people.json`.

Schemas `sitcoms3d.humans/v1`, `sitcoms3d.reid/v1`, `sitcoms3d.people/v1`. Units: pixels for 2D; 3D positions
(`joints_world`, `joints_camera`, `params.transl`, meshes) in the unit of `cameras.json`'s world, so they project
with its cameras as they are; `world_scale.metres_per_unit` (humans.json and people.json) turns them into metres
(1.0 for supplied metric cameras; an SfM world has its own unit). Sizes are metres (`height_m`, `support_gap_m`);
the body model's output for `params` is in metres: with `transl` multiplied by `metres_per_unit` it is the body in
the metric world (the world scaled by `metres_per_unit` about its origin). Older files without `world_scale`
are metric. Unknown keys are refused when a file is read back. World coordinates are those of `cameras.json`;
camera coordinates are OpenCV axes (x right, y down, z forward) of the frame's own camera. A frame with no registered camera (`calibrated: false`) is fitted
in its own camera frame with an estimated focal (`focal_px`, `focal_source`): there `joints_world` are the
camera coordinates, and its people are linked to other shots only through calibrated frames of their own shot.
Keypoints are the detections in the image's pixels; with a distorted lens (cameras.json `distortion`) the fit
used them undistorted to the pinhole camera of the frame's intrinsics. Joints are the 23-joint skeleton named in `joint_names`
(COCO-17 order, then big toe, small toe, heel for each foot; "left" is the person's left).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator

from shared.contracts.boxes import Box
from shared.stage_contract import StrictModel

HUMANS_SCHEMA = "sitcoms3d.humans/v1"
REID_SCHEMA = "sitcoms3d.reid/v1"
PEOPLE_SCHEMA = "sitcoms3d.people/v1"

FitMethod = Literal["multishot", "monocular"]


def _rows(value: list[list[float]], cols: int, name: str) -> list[list[float]]:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise ValueError(f"{name} must be a list of {cols}-vectors, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    return arr.tolist()


class BodyParameters(StrictModel):
    """The fitted body-model parameters (anny by default; see `body_model`).

    `orient` (axis-angle) and `transl` (the world's unit: times `world_scale.metres_per_unit`, metres) place the
    body root in the world; `pose` is one
    axis-angle per posed bone (`pose_bones` of the document), `shape` the model's shape vector
    (anny: six phenotype sliders in [0, 1], `shape_names` of the document).
    """

    orient: list[float] = Field(min_length=3, max_length=3)
    transl: list[float] = Field(min_length=3, max_length=3, description="world's unit (see world_scale)")
    pose: list[list[float]]
    shape: list[float]

    @field_validator("pose")
    @classmethod
    def _pose(cls, v: list[list[float]]) -> list[list[float]]:
        return _rows(v, 3, "pose")


class PersonFit(StrictModel):
    """One person in one frame."""

    track_id: int = Field(ge=0, description="the person's identity over the whole episode (people.json)")
    detection: int = Field(ge=0, description="index of the detection in this frame's keypoints")
    box: Box
    keypoints: list[list[float]] = Field(description="[23][x, y, confidence], pixels; confidence 0 = not seen")
    params: BodyParameters
    joints_world: list[list[float]] = Field(description="[23][x, y, z] world, in its unit (see world_scale)")
    joints_camera: list[list[float]] = Field(description="[23][x, y, z] this frame's camera, the world's unit")
    height_m: float = Field(gt=0.0, description="standing height of the fitted shape")
    reprojection_error_px: float = Field(ge=0.0, description="confidence-weighted mean joint error")
    cost: float = Field(ge=0.0, description="multishot: the matched pair's cost; monocular: normalised reprojection error")
    method: FitMethod
    shape_from: Literal["shot_change", "free"] = Field(
        description="shot_change: shape fixed to the track's estimate from a shot change (or fitted there)")
    calibrated: bool = Field(True, description="False: the frame has no registered camera; joints_world are in its "
                                               "camera frame, depth from an estimated focal")
    support_gap_m: float | None = Field(
        None, description="monocular fits placed with support surfaces: height of the body's lowest joint above "
                          "the floor or furniture top below it (negative: below it); null where there was none")
    flipped: bool = Field(False, description="the detection's left/right labels were fitted swapped (a better fit)")
    face_score: float | None = Field(None, ge=0.0, le=1.0, description=(
        "the detection's face_score (keypoints.json): the face detector's score around the head; null where not "
        "looked at (the head too small on screen, the frame not in the store, or an older file)"))

    @field_validator("keypoints")
    @classmethod
    def _keypoints(cls, v: list[list[float]]) -> list[list[float]]:
        return _rows(v, 3, "keypoints")

    @field_validator("joints_world", "joints_camera")
    @classmethod
    def _joints(cls, v: list[list[float]]) -> list[list[float]]:
        return _rows(v, 3, "joints")


FocalSource = Literal["cameras", "shot", "default_fov"]


class FrameHumans(StrictModel):
    image_name: str
    shot: str | None = None
    time_s: float | None = None
    calibrated: bool = Field(True, description="whether the frame has a registered camera (cameras.json)")
    focal_px: float | None = Field(None, gt=0.0, description="the focal (pixels) the fits of this frame used")
    focal_source: FocalSource | None = Field(
        None, description="cameras: the frame's own intrinsics; shot: median focal of its shot's registered frames "
                          "(relative to the image size); default_fov: the default field of view")
    people: list[PersonFit] = []
    skipped: list[str] = Field(default_factory=list, description="detections not fitted, with the reason")


class WorldScale(StrictModel):
    """How the camera world's unit relates to metres. `joints_world`, `transl` and the cameras' centres share the
    world's unit; `metres_per_unit` turns them into metres (1.0 where the world is metric)."""

    metres_per_unit: float = Field(gt=0.0)
    source: Literal["shot_changes", "supplied_metric", "assumed"] = Field(
        description="shot_changes: measured from people seen by two registered cameras at shot changes; "
                    "supplied_metric: the cameras were supplied in metres; assumed: nothing measured it (1.0)")
    samples: int = Field(0, ge=0, description="measurements (a person seen at a shot change) the estimate is made of")
    people: int | None = Field(None, ge=0, description="shot_changes: the people they come from (each counts once)")
    spread: float | None = Field(None, ge=0.0, description="relative spread (MAD / median) over those people")


class HumansFile(StrictModel):
    """`humans/humans.json`: every frame of cameras.json, in time order, with its fitted people."""

    schema_: Literal["sitcoms3d.humans/v1"] = Field(HUMANS_SCHEMA, alias="schema")
    body_model: str
    joint_names: list[str]
    pose_bones: list[str]
    shape_names: list[str]
    structure_term: bool = Field(description="whether the E_structure grid (NeRF density) was loaded, so that the "
                                             "monocular or the multi-shot fits (each by its own switch) could use it")
    world_scale: WorldScale | None = Field(None, description="the world's unit in metres (absent in older files)")
    frames: list[FrameHumans]

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    def frame(self, image_name: str) -> FrameHumans | None:
        return next((f for f in self.frames if f.image_name == image_name), None)


class ReidMatch(StrictModel):
    detection_a: int
    detection_b: int
    cost: float
    track_id: int


class ShotChange(StrictModel):
    """One shot change t -> t+1 and the Hungarian matching of its detections."""

    frame_a: str
    frame_b: str
    shot_a: str | None
    shot_b: str | None
    cost: list[list[float | None]] = Field(description="[M][N] pair costs (null: pair could not be fitted)")
    matches: list[ReidMatch]
    unmatched_a: list[int]
    unmatched_b: list[int]
    seconds: float


class ReidFile(StrictModel):
    schema_: Literal["sitcoms3d.reid/v1"] = Field(REID_SCHEMA, alias="schema")
    mode: str
    threshold: float
    shot_changes: list[ShotChange]

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class Person(StrictModel):
    """One track: a person followed within shots and across shot changes."""

    track_id: int
    frames: int
    first_frame: str
    last_frame: str
    shots: list[str | None]
    height_m: float | None = Field(description="median height over the shot changes where the person was matched, else over the fits")
    height_source: Literal["shot_change", "monocular"] | None
    shape: list[float] | None = Field(description="the shape used for this person's monocular fits")
    shot_changes_matched: int


class PeopleFile(StrictModel):
    schema_: Literal["sitcoms3d.people/v1"] = Field(PEOPLE_SCHEMA, alias="schema")
    world_scale: WorldScale | None = Field(None, description="as humans.json's (absent in older files)")
    people: list[Person]

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
