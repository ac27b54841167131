"""Settings of the humans stage (episode option key "humans")."""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Literal

from pydantic import BaseModel, Field, field_validator

from services.humans.keypoints_io import OpenPoseLayout, ParseConfig
from services.humans.keypoints_mediapipe import MediapipeConfig
from services.humans.monocular import MonocularConfig
from services.humans.multishot import MultiShotConfig
from services.humans.reid import TrackerConfig
from services.humans.structure import StructureConfig
from services.persons.detector import DetectorConfig
from shared.contracts import artifacts

KeypointSource = Literal["detect", "openpose", "coco"]


def _relative(value: str) -> str:
    path = PurePosixPath(value)
    if path.is_absolute() or ".." in path.parts or "\\" in value:
        raise ValueError(f"{value!r} must be a relative path inside the episode folder")
    return value


class HumansStageConfig(BaseModel):
    # Where 2D keypoints come from: "detect" (person boxes, then BlazePose per box, on the stored
    # frames), or precomputed detections in the episode folder: "openpose" (one OpenPose JSON per
    # frame under `openpose_dir`, named after the frame: `<image stem>_keypoints.json` as OpenPose
    # writes it, or `<image stem>.json`; sub-folders of the image name kept), "coco" (one COCO
    # keypoint file `coco_file` whose image file_name is the frame's image name or its basename).
    # Precomputed keypoints are in the source image's pixels; frames downscaled at ingest are rescaled.
    keypoints: KeypointSource = "detect"
    openpose_dir: str = "openpose"
    openpose_layout: OpenPoseLayout = "auto"
    coco_file: str = "keypoints.json"
    parse: ParseConfig = Field(default_factory=ParseConfig)

    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    blazepose: MediapipeConfig = Field(default_factory=MediapipeConfig)
    # Second box source: BlazePose on the whole frame finds one person the box detector may miss
    # (unusual poses); its landmarks' box is added when no detector box covers it.
    blazepose_boxes: bool = True
    box_overlap_iou: float = Field(0.3, ge=0.0, le=1.0)  # a BlazePose box overlapping a detector box this much is the same person
    # Keypoints of a person found that way: the whole-frame landmarks themselves, or BlazePose re-run
    # on a crop around them (see bench/humans/keypoints.py for the comparison).
    blazepose_box_keypoints: Literal["whole_frame", "crop"] = "whole_frame"

    multishot: MultiShotConfig = Field(default_factory=MultiShotConfig)
    # Pair cost above which two detections are different people. pose2sim_lab: true pairs cost <= 0.03,
    # the nearest wrong ones ~0.2; panoptic_5view: true pairs up to ~0.08 (bench/humans/panoptic.py sweep).
    no_match_threshold: float = Field(0.1, gt=0.0)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    monocular: MonocularConfig = Field(default_factory=MonocularConfig)
    monocular_batch: int = Field(32, ge=1)  # person-frames fitted together
    # Start each monocular fit from the same person's fit in the adjacent frame of the shot (fits
    # spread outwards from the shot changes); a fresh heading search competes, the lower energy wins.
    # One view alone often settles in a limb-flip minimum that a nearby fit avoids.
    monocular_propagate: bool = True
    structure: StructureConfig = Field(default_factory=StructureConfig)
    density_grid_key: str = artifacts.NERF_DENSITY_GRID

    # Torch threads while the stage runs (restored after). The fits are many small batched solves: on
    # this 2-core machine one thread ran the synthetic stage test 5x faster than torch's default two.
    torch_threads: int | None = Field(1, ge=1)  # None: leave torch's setting alone
    export_meshes: bool = False  # one mesh per person per frame under humans/meshes/
    mesh_format: Literal["glb", "obj"] = "glb"
    # "anny" (default, CC0 assets, fetched by the anny package) or "smpl": SMPL through the optional
    # smplx package (pip install 'sitcoms3d[smpl]') with the user's own licence-gated model files.
    body_model: Literal["anny", "smpl"] = "anny"
    anny_cache_dir: Path | None = None  # None: $SITCOMS3D_ANNY_CACHE_DIR or the user cache
    # An SMPL .npz or chumpy-free .pkl, or a folder holding SMPL_<GENDER>.npz|.pkl (smplx's naming).
    smpl_model_path: Path | None = None
    smpl_gender: Literal["neutral", "female", "male"] = "neutral"

    @field_validator("openpose_dir", "coco_file")
    @classmethod
    def _inside_episode(cls, v: str) -> str:
        return _relative(v)
