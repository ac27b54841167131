"""Settings of the analytics stage (episode option key "analytics")."""

from __future__ import annotations

from pydantic import Field, model_validator

from shared.stage_contract import StrictModel


class GazeConfig(StrictModel):
    """A ray passes "near" a person when its angle to their head (or to one of their joints) is within a
    tolerance: unit-free, so it holds in an SfM world whose unit is not the metre. The head tolerance is wide
    (the head nearest the ray in angle is taken): a monocular body is placed tens of centimetres off, and the ray's
    own error adds to that."""

    head_tolerance_deg: float = Field(25.0, gt=0.0, lt=90.0)
    body_tolerance_deg: float = Field(6.0, gt=0.0, lt=90.0)
    set_opacity: float = Field(0.5, gt=0.0, lt=1.0)  # the set is hit where the grid's opacity reaches this
    # People off screen count as targets where they were seen this near in time (gaze/episode.py OffscreenPeople);
    # frames instead of seconds when the frames have no time stamps. 0: only the frame's own people. A sitcom's
    # people keep their places through a scene while the cuts go back and forth: a few shots, some seconds each.
    offscreen_window_s: float = Field(10.0, ge=0.0)
    offscreen_window_frames: int = Field(12, ge=0)
    # Where the front of the face is seen (nose and both eyes at face_min_confidence): a fitted head facing away is
    # mirrored towards the camera, and the head's rotation by PnP of the face keypoints against the person's
    # rest-pose face (gaze/face_pose.py) is blended in with face_weight (1: replaces it) when it reprojects them
    # within face_max_error_px and faces the camera within face_max_elevation_deg of level.
    face_pnp: bool = True
    face_weight: float = Field(1.0, ge=0.0, le=1.0)
    face_min_confidence: float = Field(0.5, ge=0.0, le=1.0)
    face_max_error_px: float = Field(3.0, gt=0.0)
    face_max_elevation_deg: float = Field(60.0, gt=0.0, le=90.0)
    # Whether the face is seen at all: each fit's face_score, the humans stage's face detector around the head
    # (services/persons/face.py, option humans.keypoints.face). A face found (score >= face_detector_score) faces
    # the camera as above; none found: a fitted head facing the camera is mirrored away from it. Where a fit has no
    # score (a head too small on screen, the frame not in the store, a humans.json older than the score) or with
    # face_detector off, the face keypoints decide, as above.
    face_detector: bool = True
    face_detector_score: float = Field(0.75, gt=0.0, lt=1.0)


class ShotScaleThresholds(StrictModel):
    """Shot scale from the visible body fraction f (share of the body, crown to soles, inside the image) and, for a
    whole body, its frame fraction r (body height over the frame's height at the body's distance).
    f < ecu: ECU (part of the face); < cu: CU (head and shoulders); < mcu: MCU (to the chest); < ms: MS (to the
    waist); < mls: MLS (to the knees); else LS when r >= els_frame_fraction, ELS when the whole body is smaller."""

    ecu: float = Field(0.10, gt=0.0, lt=1.0)
    cu: float = Field(0.22, gt=0.0, lt=1.0)
    mcu: float = Field(0.35, gt=0.0, lt=1.0)
    ms: float = Field(0.58, gt=0.0, lt=1.0)
    mls: float = Field(0.85, gt=0.0, le=1.0)
    els_frame_fraction: float = Field(0.30, gt=0.0)
    crown_above_eyes: float = Field(0.07, ge=0.0, le=0.3)  # of the eyes-to-soles length: the top of the head

    @model_validator(mode="after")
    def _ordered(self) -> "ShotScaleThresholds":
        if not self.ecu < self.cu < self.mcu < self.ms < self.mls:
            raise ValueError("shot scale thresholds must increase: ecu < cu < mcu < ms < mls")
        return self


class MovementConfig(StrictModel):
    """Camera movement between consecutive frames of a shot (and over the whole shot)."""

    pan_deg: float = Field(0.5, gt=0.0)  # change of the optical axis' azimuth about the world's up
    tilt_deg: float = Field(0.5, gt=0.0)  # change of its elevation
    zoom_ratio: float = Field(0.02, gt=0.0)  # |focal ratio - 1|
    shot_pan_deg: float = Field(2.0, gt=0.0)
    shot_tilt_deg: float = Field(2.0, gt=0.0)
    shot_zoom_ratio: float = Field(0.05, gt=0.0)


class AnalyticsConfig(StrictModel):
    gaze: GazeConfig = Field(default_factory=GazeConfig)
    shot_scale: ShotScaleThresholds = Field(default_factory=ShotScaleThresholds)
    movement: MovementConfig = Field(default_factory=MovementConfig)
    sensor_diagonal_mm: float = Field(43.27, gt=0.0)  # a 36 x 24 mm frame: the 35 mm equivalent focal
    fov_bin_deg: float = Field(5.0, gt=0.0)
    plots: bool = True
    use_density_grid: bool = True  # march the NeRF's grid for set targets when it is there and trusted
