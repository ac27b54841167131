"""The analytics stage's documents: `analytics/gaze.json` (schema sitcoms3d.gaze/v1) and
`analytics/analytics.json` (schema sitcoms3d.analytics/v1).

World coordinates are those of `cameras.json` (its unit: `units` says whether distances are metres, through
humans.json's `world_scale`, or world units); camera coordinates are OpenCV axes. A frame without a registered
camera (`calibrated: false`) has its gaze rays in its own camera frame, and no set target.
"""

from __future__ import annotations

from typing import Literal

from pydantic import ConfigDict, Field

from shared.stage_contract import StrictModel

GAZE_SCHEMA = "sitcoms3d.gaze/v1"
ANALYTICS_SCHEMA = "sitcoms3d.analytics/v1"

Vec3 = tuple[float, float, float]
ShotScale = Literal["ECU", "CU", "MCU", "MS", "MLS", "LS", "ELS"]
SHOT_SCALES: tuple[str, ...] = ("ECU", "CU", "MCU", "MS", "MLS", "LS", "ELS")  # closest to widest
Movement = Literal["static", "pan", "tilt", "zoom"]
Units = Literal["m", "world"]
GazeSource = Literal["body_head", "face_pnp", "fused"]


class GazeTarget(StrictModel):
    """What a gaze ray meets first: another person (by track), the set (density grid), or nothing."""

    kind: Literal["person", "set", "none"]
    track_id: int | None = Field(None, description="kind person: the track looked at")
    part: Literal["head", "body"] | None = Field(None, description="kind person: passed nearest their head or body")
    distance: float | None = Field(None, ge=0.0, description="along the ray to the target, in `units`")
    point: Vec3 | None = Field(None, description="the point looked at (world; camera frame when not calibrated)")
    seen_in: str | None = Field(None, description="kind person: the frame their position is from when they are not in "
                                                 "the ray's own frame (seen near it in time)")


class PersonGaze(StrictModel):
    track_id: int = Field(ge=0)
    detection: int = Field(ge=0)
    origin: Vec3 = Field(description="midpoint of the eyes (world)")
    direction: Vec3 = Field(description="unit gaze direction (world): the fitted head's forward axis")
    direction_camera: Vec3 = Field(description="the same direction in this frame's camera (OpenCV axes)")
    confidence: float = Field(ge=0.0, le=1.0, description="the face detector's score around the head (humans "
                              "face_score) where it looked, else the face keypoints' mean detection confidence")
    source: GazeSource = Field(description="body_head: the fitted body model's head bone; face_pnp: the head turned to "
                                           "fit the detected face keypoints (PnP); fused: a blend of the two")
    face_towards_camera: bool = Field(description="the gaze points towards the camera (the face can be seen)")
    target: GazeTarget


class FrameGaze(StrictModel):
    image_name: str
    shot: str | None = None
    time_s: float | None = None
    calibrated: bool = True
    people: list[PersonGaze] = Field(default_factory=list)


class CrossShotGaze(StrictModel):
    """A gaze ray of the last frame of a shot followed into the first frame of the next (the cut's other camera)."""

    frame_a: str
    frame_b: str
    track_id: int = Field(description="the looker, in frame_a")
    lands_on_track: int | None = Field(description="the person of frame_b the ray passes near first, if any")
    pixel_b: tuple[float, float] | None = Field(
        description="where the ray's target point (the person's head or joint, else the set) lands in frame_b's "
                    "image; null without a target point or when it is behind frame_b's camera")
    in_image_b: bool = Field(description="pixel_b lies inside frame_b's image")


class GazeFile(StrictModel):
    schema_: Literal["sitcoms3d.gaze/v1"] = Field(GAZE_SCHEMA, alias="schema")
    units: Units
    metres_per_unit: float | None = Field(description="from humans.json's world_scale; null: unknown")
    set_targets: bool = Field(description="whether the set (the NeRF density grid) was marched for targets")
    frames: list[FrameGaze]
    shot_changes: list[CrossShotGaze] = Field(default_factory=list)

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    def frame(self, image_name: str) -> FrameGaze | None:
        return next((f for f in self.frames if f.image_name == image_name), None)


class PersonFraming(StrictModel):
    track_id: int
    distance: float = Field(ge=0.0, description="camera centre to the pelvis, in `units`")
    visible_fraction: float = Field(ge=0.0, le=1.0, description="share of the body, crown to soles, inside the image")
    frame_fraction: float = Field(ge=0.0, description="the body's height over the frame's height at its distance")
    shot_scale: ShotScale


class FrameCinematography(StrictModel):
    image_name: str
    shot: str | None = None
    calibrated: bool
    fov_h_deg: float
    fov_v_deg: float
    focal_35mm: float = Field(description="35 mm equivalent focal (mm) across the diagonal (43.27 mm)")
    camera_height: float | None = Field(None, description="above the floor, in `units`; null without a camera or floor")
    tilt_deg: float | None = Field(None, description="optical axis above (+) or below (-) the horizon")
    people: list[PersonFraming] = Field(default_factory=list)
    shot_scale: ShotScale | None = Field(None, description="the scale of the closest person; null without people")
    movement: list[Movement] = Field(default_factory=list, description="against the previous frame of the shot")


class LooksAt(StrictModel):
    """Per shot, who looks at whom and for how long: one row per (looker, target)."""

    shot: str | None
    track_id: int
    target: Literal["person", "set", "none"]
    target_track_id: int | None = None
    frames: int = Field(ge=1)
    seconds: float | None = Field(None, description="null when the frames have no time stamps")


class ShotStats(StrictModel):
    shot: str | None
    first_frame: str
    frames: int
    seconds: float | None
    shot_scale: ShotScale | None = Field(description="the commonest frame scale of the shot")
    movement: list[Movement] = Field(description="pan / tilt / zoom over the whole shot, else static")
    pan_deg: float
    tilt_deg: float
    zoom_ratio: float = Field(description="last frame's focal over the first's")


class Histogram(StrictModel):
    edges: list[float]
    counts: list[int]


class TrackScreenTime(StrictModel):
    track_id: int
    frames: int
    seconds: float | None


class ShotLengthStats(StrictModel):
    shots: int
    unit: Literal["s", "frames"]
    mean: float
    median: float
    min: float
    max: float


class CameraPlacement(StrictModel):
    image_name: str
    shot: str | None
    position: Vec3
    forward: Vec3


class EpisodeAnalytics(StrictModel):
    fov_histogram: Histogram = Field(description="horizontal field of view, degrees, every frame")
    shot_scale_counts: dict[str, int]
    shot_lengths: ShotLengthStats
    screen_time: list[TrackScreenTime]
    cameras: list[CameraPlacement] = Field(description="registered cameras, for the top-down map")
    people_floor_points: list[tuple[float, float]] = Field(
        description="fitted pelvises projected on the floor plane (its two horizontal axes), for the heat map")


class AnalyticsFile(StrictModel):
    schema_: Literal["sitcoms3d.analytics/v1"] = Field(ANALYTICS_SCHEMA, alias="schema")
    units: Units
    metres_per_unit: float | None
    up: Vec3 = Field(description="the world's up (the cameras' mean up)")
    floor_height: float | None = Field(description="the floor's height along `up`, world units")
    floor_source: Literal["sfm_points", "people_feet"] | None
    frames: list[FrameCinematography]
    shots: list[ShotStats]
    looks_at: list[LooksAt]
    episode: EpisodeAnalytics
    plots: list[str] = Field(default_factory=list, description="PNG artifact keys")

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
