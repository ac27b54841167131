"""The trained NeRF of an episode as clients see it: its artifacts' records, the scene summary, render requests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, field_validator, model_validator

from shared.contracts.cameras import Matrix, check_matrix
from shared.errors import InputError
from shared.geometry.conventions import floor_axes
from shared.stage_contract import StrictModel

SCENE_SCHEMA = "sitcoms3d.scene/v1"

Vec3 = tuple[float, float, float]


class SceneBoxConfig(StrictModel):
    """How the NeRF stage derives its box from the sparse points (option `nerf.scene_box`)."""

    percentile_low: float = Field(2.0, ge=0.0, le=50.0)
    percentile_high: float = Field(98.0, ge=50.0, le=100.0)
    margin: float = Field(0.1, ge=0.0)  # fraction of each side added on both ends
    include_cameras: bool = False  # grow the box to hold every camera centre too
    # gravity_aligned (the NeRF stage passes the cameras' up, conventions.camera_up): the percentile box is taken along
    # up and two horizontal axes, grown `floor_margin` of its height more below, and the world box holds its corners.
    # An SfM world tilted from gravity (generated demos: 7 deg) otherwise cuts the floor with the box's bottom face,
    # and the NeRF piles the floor's colour on that face (seed-11 demo, depth loss on: matter 0.1-0.5 m above the
    # floor, support floor 28 cm up); SfM finds almost no point on a plain floor (seed 11: 12 of 2,602). Opt-in: inside
    # the box, the quick NeRF's plain floor sinks instead (27 and 24 cm below the truth on the two demos), though
    # training PSNR rises (depth loss on, quick: 22.7 -> 27.7 dB seed 11, 18.3 -> 19.8 dB default seed).
    gravity_aligned: bool = False
    floor_margin: float = Field(0.15, ge=0.0)
    min_side: float = Field(1e-3, gt=0.0)  # degenerate point sets still get a usable box


class SceneBox(BaseModel):
    """`nerf/scene_box.json`: an axis-aligned world box; model coordinates are `(world - center) / scale`,
    inside [-1, 1]^3."""

    aabb_min: Vec3
    aabb_max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "SceneBox":
        if not all(lo < hi for lo, hi in zip(self.aabb_min, self.aabb_max)):
            raise InputError(f"scene box min {self.aabb_min} must be below max {self.aabb_max} on every axis")
        return self

    @property
    def center(self) -> np.ndarray:
        return (np.asarray(self.aabb_min) + np.asarray(self.aabb_max)) / 2.0

    @property
    def scale(self) -> float:
        """World units per model unit: the longest half-side."""
        return float(np.max(np.asarray(self.aabb_max) - np.asarray(self.aabb_min)) / 2.0)

    def world_to_model_matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] /= self.scale
        m[:3, 3] = -self.center / self.scale
        return m

    def model_to_world_matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] *= self.scale
        m[:3, 3] = self.center
        return m

    # Points are numpy arrays or torch tensors (kept on their device and dtype; this module does not import torch).
    def world_to_model(self, points: Any) -> Any:
        if hasattr(points, "new_tensor"):
            return (points - points.new_tensor(self.center)) / self.scale
        return (np.asarray(points, dtype=float) - self.center) / self.scale

    def model_to_world(self, points: Any) -> Any:
        if hasattr(points, "new_tensor"):
            return points * self.scale + points.new_tensor(self.center)
        return np.asarray(points, dtype=float) * self.scale + self.center

    def model_aabb(self) -> tuple[np.ndarray, np.ndarray]:
        """The box in model space (a sub-box of [-1, 1]^3 touching it on the longest axis)."""
        lo = self.world_to_model(np.asarray(self.aabb_min))
        hi = self.world_to_model(np.asarray(self.aabb_max))
        return np.asarray(lo), np.asarray(hi)

    def save(self, path: Path) -> None:
        Path(path).write_text(self.to_json())

    def to_json(self) -> str:
        doc = self.model_dump()
        doc["center"] = self.center.tolist()
        doc["scale"] = self.scale
        doc["world_to_model"] = self.world_to_model_matrix().tolist()
        return json.dumps(doc, indent=1)

    @classmethod
    def load(cls, path: Path) -> "SceneBox":
        doc = json.loads(Path(path).read_text())
        return cls(aabb_min=tuple(doc["aabb_min"]), aabb_max=tuple(doc["aabb_max"]))

    @classmethod
    def from_points(
        cls,
        points: np.ndarray | None,
        camera_centers: np.ndarray | None = None,
        config: SceneBoxConfig | None = None,
        up: np.ndarray | None = None,
    ) -> "SceneBox":
        """Percentile box of the sparse points (outliers dropped), grown by a margin; with gravity's `up` (world),
        taken along up and two horizontal axes and grown `floor_margin` more below (see SceneBoxConfig), the world
        box holding its corners."""
        cfg = config or SceneBoxConfig()
        pts = np.zeros((0, 3)) if points is None else np.asarray(points, dtype=float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        cams = np.zeros((0, 3)) if camera_centers is None else np.asarray(camera_centers, dtype=float).reshape(-1, 3)
        if len(pts) == 0 and len(cams) == 0:
            raise InputError("scene box needs sparse points or camera centres")
        if up is not None:
            up = np.asarray(up, dtype=float) / np.linalg.norm(up)
        rot = np.eye(3) if up is None else np.stack([*floor_axes(up), up])
        pts, cams = pts @ rot.T, cams @ rot.T  # rows of `rot`: the box's axes in world coordinates
        if len(pts) > 0:
            lo = np.percentile(pts, cfg.percentile_low, axis=0)
            hi = np.percentile(pts, cfg.percentile_high, axis=0)
        else:
            lo, hi = cams.min(axis=0), cams.max(axis=0)
        if cfg.include_cameras and len(cams) > 0:
            lo, hi = np.minimum(lo, cams.min(axis=0)), np.maximum(hi, cams.max(axis=0))
        side = np.maximum(hi - lo, cfg.min_side)
        mid = (lo + hi) / 2.0
        lo, hi = mid - side * (0.5 + cfg.margin), mid + side * (0.5 + cfg.margin)
        if up is not None:
            lo[2] -= cfg.floor_margin * side[2]
            corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])])
            world = corners @ rot  # back to world axes
            lo, hi = world.min(axis=0), world.max(axis=0)
        return cls(aabb_min=tuple(float(v) for v in lo), aabb_max=tuple(float(v) for v in hi))


class SelectedViews(BaseModel):
    """`nerf/selected_views.json`: the frames NeRF-W trained on, in the order of its appearance embeddings."""

    views: list[str]
    person_pixels: dict[str, int] = Field(default_factory=dict)


class TrainingCurvePoint(BaseModel):
    step: int
    time_s: float
    psnr: float
    loss: float | None = None  # mean training loss since the previous point; null at step 0


class RenderTimes(BaseModel):
    """What the NeRF stage rendered after training and how long it took (wall seconds on the worker)."""

    heldout_views: int = 0
    heldout_pixels: int = 0
    heldout_seconds: float = 0.0
    orbit_frames: int = 0  # 0: no orbit video
    orbit_size: tuple[int, int] | None = None  # width, height
    orbit_seconds: float = 0.0
    threads: int | None = None  # torch intra-op threads the renders started on (the trainer's policy)


class NerfTraining(BaseModel):
    """`nerf/training.json`."""

    steps: int
    train_seconds: float
    final_psnr: float
    final_loss: float | None = None  # null where no step ran in this run (resumed at max_steps)
    stopped_by: str  # "max_steps" or "time_budget"
    resumed_from_step: int = 0
    curve: list[TrainingCurvePoint] = Field(default_factory=list)
    renders: RenderTimes | None = None  # beside train_seconds; null until the renders after training ran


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


class RenderRequest(StrictModel):
    """A pinhole camera to render the static set from (OpenCV axes, like the frames of cameras.json)."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0.0, allow_inf_nan=False)
    fy: float = Field(gt=0.0, allow_inf_nan=False)
    cx: float = Field(allow_inf_nan=False)
    cy: float = Field(allow_inf_nan=False)
    camtoworld: Matrix = Field(description="4x4 camera-to-world, camera x right, y down, z forward")
    appearance_frame: str | None = Field(None, description="a trained frame's image_name; default: the mean look")
    people_frame: str | None = Field(
        None, description="draw the fitted people of this frame (an image_name of humans.json) as shaded body "
        "meshes, composited with the set by depth; needs the humans stage")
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
