"""The trained NeRF of an episode as clients see it: its artifacts' records, the scene summary, render requests."""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, Field, field_validator

from shared.contracts.cameras import Matrix, check_matrix

SCENE_SCHEMA = "sitcoms3d.scene/v1"

Vec3 = tuple[float, float, float]


class SelectedViews(BaseModel):
    """`nerf/selected_views.json`: the frames NeRF-W trained on, in the order of its appearance embeddings."""

    views: list[str]
    person_pixels: dict[str, int] = Field(default_factory=dict)


class TrainingCurvePoint(BaseModel):
    step: int
    time_s: float
    psnr: float
    loss: float | None = None  # mean training loss since the previous point; null at step 0


class NerfTraining(BaseModel):
    """`nerf/training.json`."""

    steps: int
    train_seconds: float
    final_psnr: float
    final_loss: float | None = None  # null where no step ran in this run (resumed at max_steps)
    stopped_by: str  # "max_steps" or "time_budget"
    resumed_from_step: int = 0
    curve: list[TrainingCurvePoint] = Field(default_factory=list)


class SceneBoxOut(BaseModel):
    """World box of the NeRF; model coordinates are `world_to_model @ [x, y, z, 1]`, inside [-1, 1]^3."""

    aabb_min: Vec3
    aabb_max: Vec3
    center: Vec3
    scale: float = Field(description="world units per model unit")
    world_to_model: Matrix
    model_to_world: Matrix


class TrainingSummary(BaseModel):
    steps: int
    train_seconds: float
    final_psnr: float = Field(description="dB on training rays (static colour)")
    stopped_by: str


class DensityGridInfo(BaseModel):
    key: str
    shape: tuple[int, int, int] = Field(description="sigma[i, j, k] with i along world x, j along y, k along z")
    world_to_grid: Matrix = Field(description="world point -> continuous voxel index; voxel centres are integers")
    voxel_size: Vec3


class NerfArtifacts(BaseModel):
    """Artifact keys (relative to the episode) of the NeRF stage; null where the stage did not write one."""

    checkpoint: str | None = None
    density_grid: str | None = None
    mesh: str | None = None  # PLY
    mesh_glb: str | None = None
    video: str | None = None
    renders: list[str] = Field(default_factory=list)


class SceneInfo(BaseModel):
    schema_: Literal["sitcoms3d.scene/v1"] = Field(SCENE_SCHEMA, alias="schema")
    episode_id: str
    scene_box: SceneBoxOut
    training: TrainingSummary
    views: list[str] = Field(description="the frames trained on (nerf/selected_views.json)")
    appearance_frames: list[str] = Field(description="image names usable as a render's appearance_frame")
    density_grid: DensityGridInfo | None
    artifacts: NerfArtifacts

    model_config = {"populate_by_name": True}


class RenderRequest(BaseModel):
    """A pinhole camera to render the static set from (OpenCV axes, like the frames of cameras.json)."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0.0, allow_inf_nan=False)
    fy: float = Field(gt=0.0, allow_inf_nan=False)
    cx: float = Field(allow_inf_nan=False)
    cy: float = Field(allow_inf_nan=False)
    camtoworld: Matrix = Field(description="4x4 camera-to-world, camera x right, y down, z forward")
    appearance_frame: str | None = Field(None, description="a trained frame's image_name; default: the mean look")
    output: Literal["rgb", "depth"] = Field(
        "rgb", description="rgb: 8-bit RGB PNG; depth: 16-bit grey PNG of z-depth in world units x 1000 "
        "(millimetres for a metric world), 0 where no surface")

    @field_validator("camtoworld")
    @classmethod
    def _rigid(cls, v: Matrix) -> Matrix:
        m = np.asarray(check_matrix(v, 4, 4, "camtoworld"))
        rot = m[:3, :3]
        if not np.allclose(m[3], [0, 0, 0, 1], atol=1e-6):
            raise ValueError("camtoworld's last row must be [0, 0, 0, 1]")
        if not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) or np.linalg.det(rot) < 0:
            raise ValueError("camtoworld's rotation must be orthonormal with determinant +1")
        return m.tolist()

    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def c2w(self) -> np.ndarray:
        return np.asarray(self.camtoworld, dtype=float)
