"""`truth.json` of a generated sitcom episode (schema sitcoms3d.synthetic_truth/v1): everything the renderer knew.

Written by shared/synthetic/sitcom (beside, never inside, the episode folder the pipeline reads). Units: metres,
world Z up, floor at z = 0; pixels follow `cameras.json` (shared/contracts/cameras.py: OpenCV axes, pixel (u, v)
covers [u, u+1) x [v, v+1)). Paths are relative to the folder holding truth.json.

* `cameras`: the true cameras file (sitcoms3d.cameras/v1), one entry per frame, `image_name` as in episode.json.
* `set`: the set's geometry (`StaticScene`: room and furniture boxes, their texture seed); `objects`: the named
  furniture that actors may look at, with centres.
* `actors`: identity (`actor_id`, `name`), anny phenotype (gender, age, muscle, weight, height, proportions in
  [0, 1]), standing height of the rest mesh, part colours.
* `shots`: per shot its camera rig, first/last frame; `shot_changes`: consecutive frames (a, b) across each cut.
* `frames[]`: per frame the image name, shot, rig, time; `set_depth` (.npy float32 [H, W], camera-space z of the
  set alone, people removed) and `labels` (PNG uint8 [H, W]: 0 none, else 1 + actor_id of the person covering
  most of the pixel); `people[]` per actor in front of the camera:
  - `joints_world` [23][3] and `joints_px` [23][2] in `joint_names` order (shared/contracts/keypoints.py,
    anny's COCO regressor), `joints_depth` [23] camera z, `joint_visible` [23]: inside the image and not hidden
    by the set or another person (self-occlusion is not counted, as in COCO labels);
  - `box` (visible pixels of `labels`, None if none), `amodal_box` (all projected vertices, clipped),
    `visible_pixels` / `unoccluded_pixels` (pixels shown / pixels in front of the set ignoring other people),
    `distance_m` (camera centre to pelvis);
  - `head` (midpoint of the eyes), `gaze` (unit: the head bone's forward axis), `gaze_target` (kind "person"
    with the actor's name, "object" with the furniture name, or "none" when the head could not turn to the
    wanted target: farther than `GAZE_TARGET_DEG` from the gaze ray);
  - `body`: anny parameters (`orient` axis-angle and `transl` of the root, `pose` one axis-angle per bone of
    `pose_bones`, `phenotype`), `action` (standing, walking, seated).
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field

from shared.contracts.boxes import Box
from shared.contracts.cameras import CamerasFile
from shared.stage_contract import StrictModel
from shared.synthetic.scene import StaticScene

TRUTH_SCHEMA = "sitcoms3d.synthetic_truth/v1"
GAZE_TARGET_DEG = 10.0

Vec3 = list[float]


class TruthActor(StrictModel):
    actor_id: int = Field(ge=0)
    name: str
    phenotype: list[float] = Field(min_length=6, max_length=6)
    height_m: float = Field(gt=0)
    colours: dict[str, list[float]]
    seated: bool


class TruthObject(StrictModel):
    name: str
    centre: Vec3


class TruthShot(StrictModel):
    shot: str
    rig: str
    first_frame: str
    last_frame: str
    frames: int = Field(ge=1)
    subject: str | None


class ShotChangeFrames(StrictModel):
    frame_a: str
    frame_b: str
    shot_a: str
    shot_b: str


class GazeTarget(StrictModel):
    kind: Literal["person", "object", "none"]
    name: str | None = None


class TruthBody(StrictModel):
    orient: Vec3
    transl: Vec3
    pose: list[Vec3]
    phenotype: list[float]


class TruthPerson(StrictModel):
    actor_id: int
    name: str
    joints_world: list[Vec3]
    joints_px: list[list[float]]
    joints_depth: list[float]
    joint_visible: list[bool]
    box: Box | None
    amodal_box: Box | None
    visible_pixels: int = Field(ge=0)
    unoccluded_pixels: int = Field(ge=0)
    distance_m: float
    head: Vec3
    gaze: Vec3
    gaze_target: GazeTarget
    action: Literal["standing", "walking", "seated"]
    body: TruthBody


class TruthFrame(StrictModel):
    image_name: str
    index: int = Field(ge=0)
    shot: str
    rig: str
    time_s: float
    set_depth: str | None
    labels: str
    people: list[TruthPerson]


class SyntheticTruth(StrictModel):
    schema_: Literal["sitcoms3d.synthetic_truth/v1"] = Field(TRUTH_SCHEMA, alias="schema")
    units: Literal["m"] = "m"
    up_axis: Literal["z"] = "z"
    fps: float
    width: int
    height: int
    joint_names: list[str]
    pose_bones: list[str]
    shape_names: list[str]
    config: dict
    set: StaticScene
    objects: list[TruthObject]
    actors: list[TruthActor]
    cameras: CamerasFile
    shots: list[TruthShot]
    shot_changes: list[ShotChangeFrames]
    frames: list[TruthFrame]
    video: str | None = None  # the episode as H.264 mp4 (relative to truth.json), about 24 fps: frame k shows from k / fps

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    def frame(self, image_name: str) -> TruthFrame | None:
        return next((f for f in self.frames if f.image_name == image_name), None)

    def to_json(self) -> str:
        return self.model_dump_json(by_alias=True, indent=1)
