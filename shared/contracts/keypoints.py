"""The humans stage's 2D detections: `humans/keypoints.json` (schema sitcoms3d.keypoints/v1) and the
per-person keypoints every humans module passes around.

Joints are the 23-joint skeleton of `JOINT_NAMES` (COCO-17 order, then big toe, small toe, heel for
each foot; "left" is the person's left), pixels of the frame, confidence in [0, 1]. Unknown keys are
refused when a stored file is read back.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator

from shared.contracts.boxes import Box
from shared.stage_contract import StrictModel

JOINT_NAMES: Final[tuple[str, ...]] = (
    "nose",
    "left_eye",
    "right_eye",
    "left_ear",
    "right_ear",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_big_toe",
    "right_big_toe",
    "left_small_toe",
    "right_small_toe",
    "left_heel",
    "right_heel",
)
NUM_JOINTS: Final[int] = len(JOINT_NAMES)
NUM_JOINTS: Final[int] = len(JOINT_NAMES)


class StoredModel(StrictModel):
    model_config = ConfigDict(extra="forbid")


class PersonKeypoints(StrictModel):
    """One person's 2D keypoints on the 23-joint skeleton (JOINT_NAMES)."""

    joints: list[list[float]]  # [23,2] pixels; 0 where confidence is 0
    confidence: list[float]  # [23] in [0,1]
    box: Box
    score: float = Field(ge=0.0, le=1.0)  # mean confidence of the usable joints
    source: str = ""  # layout it came from: body25, body25b, coco17, blazepose33, ...
    image: str | None = None
    index: int = 0  # position of the detection in its source file
    # The face detector's score in a window around the head, on the frame (services/persons/face.py): a face seen,
    # not just a nose and eyes labelled; None where not looked at (the check off, the head too small on screen,
    # the frame not in the store, or an older file).
    face_score: float | None = Field(None, ge=0.0, le=1.0)

    @field_validator("joints")
    @classmethod
    def _joints_shape(cls, v: list[list[float]]) -> list[list[float]]:
        arr = np.asarray(v, dtype=float)
        if arr.shape != (NUM_JOINTS, 2):
            raise ValueError(f"joints must be [{NUM_JOINTS},2], got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("joints have non-finite values")
        return arr.tolist()

    @field_validator("confidence")
    @classmethod
    def _conf_shape(cls, v: list[float]) -> list[float]:
        arr = np.asarray(v, dtype=float)
        if arr.shape != (NUM_JOINTS,):
            raise ValueError(f"confidence must be [{NUM_JOINTS}], got {arr.shape}")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0) or np.any(arr > 1):
            raise ValueError("confidence must be finite and in [0, 1]")
        return arr.tolist()

    def xy(self) -> np.ndarray:
        return np.asarray(self.joints, dtype=float)

    def conf(self) -> np.ndarray:
        return np.asarray(self.confidence, dtype=float)

    def scale(self) -> float:
        """Person size in pixels for normalising residuals: the larger side of the box."""
        return max(self.box.width, self.box.height, 1.0)


class SkippedDetection(StrictModel):
    image: str | None
    index: int
    reason: str


class KeypointFrame(StrictModel):
    """The detections of one image: kept people and skipped ones with reasons."""

    image: str
    people: list[PersonKeypoints] = Field(default_factory=list)
    skipped: list[SkippedDetection] = Field(default_factory=list)


class KeypointsFile(StrictModel):
    """`humans/keypoints.json` (schema sitcoms3d.keypoints/v1): the 2D detections of every registered frame."""

    schema_: Literal["sitcoms3d.keypoints/v1"] = Field("sitcoms3d.keypoints/v1", alias="schema")
    source: str  # detect | openpose | coco
    joint_names: list[str] = Field(default_factory=lambda: list(JOINT_NAMES))
    frames: list[KeypointFrame]

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
