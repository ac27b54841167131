"""Settings of the humans stage (episode option key "humans") and its presets.

Every section refuses unknown keys (`StrictModel`). The sections: `keypoints` (keypoints/config.py),
`multishot`, `monocular` and `structure` (fit/config.py), `tracker` (within-shot tracking). Importing
this module pulls pydantic, numpy and (through the person detector's settings) cv2, not torch.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, field_validator

from services.humans.fit.config import MonocularConfig, MultiShotConfig, StructureConfig
from services.humans.keypoints.config import KeypointsConfig
from shared.contracts import artifacts
from shared.stage_contract import StrictModel


class TrackerConfig(StrictModel):
    """Within-shot tracking (reid.track_shot)."""

    min_similarity: float = Field(0.3, ge=0.0, le=1.0)  # below: not the same person
    keypoint_weight: float = Field(0.5, ge=0.0, le=1.0)  # blend of keypoint similarity vs box IoU
    max_gap: int = Field(5, ge=0)  # frames a track may go unseen and still be continued
    oks_kappa: float = Field(0.1, gt=0.0)  # keypoint similarity falloff, fraction of person size
    # Share of a track's last box velocity (pixels per frame) carried forward before comparing it with a frame's
    # detections: a person walking across a low-frame-rate shot (the demos sample 3 fps) moves more than the
    # IoU and keypoint similarity tolerate. Off by default: 0.5 with oks_kappa 0.2 left the default demo as it is
    # and on seed 11 cut the extra tracks from 8 to 1 and the detections given another actor's track from 2 to 0,
    # heights from a shot change 17.4 -> 9.5 cm, monocular pelvis 30.3 -> 28.7 cm, but the scale-free heights
    # 5.0 -> 7.6 % and gaze looks-at top-1 69.2 -> 65.4 % (bench.sitcom.rescore).
    velocity: float = Field(0.0, ge=0.0, le=1.0)


class WorldScaleConfig(StrictModel):
    """The metres per unit of the camera world (world_scale.py): the fits run in metres."""

    # auto: cameras the SfM stage reconstructed are measured from the people seen at shot changes, supplied
    # cameras are taken as metric; measure: always measured; metric: never (the cameras are in metres).
    source: Literal["auto", "measure", "metric"] = "auto"
    # A pair of detections measures the scale when its triangulation reprojects within this fraction of the
    # person's size (reid.triangulation_cost; unit-free) and it is the pair's one-to-one best.
    max_pair_cost: float = Field(0.05, gt=0.0)
    min_bones: int = Field(4, ge=1)  # limbs triangulated in front of both cameras for one measurement
    # Limb length ratios (triangulated / reference) spread more than this (MAD / median): not one person.
    max_limb_spread: float = Field(0.15, gt=0.0)


class HumansStageConfig(StrictModel):
    # `{"keypoints": "openpose"}` is short for `{"keypoints": {"source": "openpose"}}`.
    keypoints: KeypointsConfig = Field(default_factory=KeypointsConfig)

    multishot: MultiShotConfig = Field(default_factory=MultiShotConfig)
    # Pair cost above which two detections are different people. pose2sim_lab: true pairs cost <= 0.03,
    # the nearest wrong ones ~0.2; panoptic_5view: true pairs <= 0.05, wrong ones from 0.035 (the assignment
    # refuses those; F1 0.995 at 0.05-0.1, bench/humans/panoptic.py sweep); the generated demos (default, seed 11):
    # true pairs 0.007-0.045, wrong ones from 0.046, one at 0.112.
    no_match_threshold: float = Field(0.1, gt=0.0)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    world_scale: WorldScaleConfig = Field(default_factory=WorldScaleConfig)
    monocular: MonocularConfig = Field(default_factory=MonocularConfig)
    monocular_batch: int = Field(32, ge=1)  # person-frames fitted together
    # Start each monocular fit from the same person's fit in the adjacent frame of the shot (fits
    # spread outwards from the shot changes); a fresh heading search competes, the lower energy wins.
    # One view alone often settles in a limb-flip minimum that a nearby fit avoids.
    monocular_propagate: bool = True
    # False: only the multi-shot fits at the shot changes, the other detections left unfitted (a benchmark of the
    # multi-shot fits and heights: bench/sitcom/multishot.py; the monocular rounds are most of the stage's time).
    monocular_fits: bool = True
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
    # Server paths: the CLI may set them, the API refuses them (OPERATOR_KEYS); a server uses the environment.
    anny_cache_dir: Path | None = None  # None: $SITCOMS3D_ANNY_CACHE_DIR or the user cache
    # An SMPL .npz or chumpy-free .pkl, or a folder holding SMPL_<GENDER>.npz|.pkl (smplx's naming).
    smpl_model_path: Path | None = None  # None: $SITCOMS3D_SMPL_MODEL_PATH
    smpl_gender: Literal["neutral", "female", "male"] = "neutral"

    @field_validator("keypoints", mode="before")
    @classmethod
    def _source_name(cls, v: Any) -> Any:
        return {"source": v} if isinstance(v, str) else v


# Keys naming server paths (where to write a ~790 MB cache, which file to read as a model): set by the server
# operator, refused in a tenant's request (services.api.services.episodes).
OPERATOR_KEYS = ("anny_cache_dir", "smpl_model_path")


def _stages(root_iters: int, full_iters: int) -> list[dict[str, Any]]:
    return [{"iters": root_iters, "free": ["root"]}, {"iters": full_iters}]


# Partial overrides of the defaults (StageSpec.presets). quick: what the fast tests use (fewer
# iterations and headings); quality: more of both, for a final run.
HUMANS_PRESETS: Mapping[str, Mapping[str, Any]] = {
    "quick": {
        "multishot": {"n_yaw": 2, "hypothesis_iters": 4, "fit": {"stages": _stages(4, 20)}},
        "monocular": {"n_yaw": 4, "hypothesis_iters": 4, "structure_iters": 6, "fit": {"stages": _stages(4, 12)}},
    },
    "default": {},
    "quality": {
        "multishot": {"n_yaw": 8, "hypothesis_iters": 8, "fit": {"stages": _stages(10, 60)}},
        "monocular": {"n_yaw": 12, "hypothesis_iters": 8, "structure_iters": 20, "fit": {"stages": _stages(8, 40)}},
    },
}
