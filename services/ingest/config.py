"""Settings of the ingest step: which files count, how shots are cut and frames sampled, how people are masked."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from services.humans.keypoints.config import MaskerKeypointsConfig
from services.persons.detector import DetectorConfig
from services.persons.masker import MaskerConfig, MaskerName
from services.persons.segmentation import SegmentationConfig
from shared.stage_contract import StrictModel


def _normalise_extensions(values: list[str]) -> list[str]:
    return sorted({v.lower().lstrip(".") for v in values if v.strip(".")})


class IngestConfig(StrictModel):
    """The ingest stage's options (episode option key "ingest")."""

    # extensions without the dot, matched case-insensitively
    image_extensions: list[str] = Field(default_factory=lambda: ["jpg", "jpeg", "png"], validate_default=True)
    video_extensions: list[str] = Field(default_factory=lambda: ["mp4", "mkv", "avi", "mov"], validate_default=True)
    max_image_bytes: int = Field(200 * 1024**2, gt=0)
    max_video_bytes: int = Field(20 * 1024**3, gt=0)
    manifest_name: str = "episode.json"

    # Shot cuts (PySceneDetect). threshold None: the detector's own default (content 27, adaptive 3).
    shot_detector: Literal["content", "adaptive"] = "content"
    shot_threshold: float | None = Field(None, gt=0)
    min_shot_frames: int = Field(15, ge=1)  # a cut closer than this to the previous one is ignored

    # Frames: the first and last frame of every shot, plus samples inside it at this rate (0: none).
    sample_fps: float = Field(0.5, ge=0.0)
    max_long_side: int = Field(1920, ge=16)  # larger frames/images are downscaled to this
    jpeg_quality: int = Field(95, ge=1, le=100)

    # Person masks. Masks given in episode.json are used as they are (not dilated).
    # "people": everyone the humans stage's keypoint front end finds (`keypoints`: box detector, BlazePose on the
    # whole frame and its peel passes), segmented. "segmentation": the box detector's boxes alone, segmented.
    # "boxes": the detector's boxes filled. "none". On the default and seed-11 demo episodes "people" masks 78 % and
    # 89 % of the true person pixels, "segmentation" 57 % and 46 % (93-97 % of either's pixels on a person grown by
    # the dilation), for about 0.17 s more CPU a 640x360 frame (`python -m bench.sitcom.masks`).
    masker: MaskerName = "people"
    dilation_px: int | None = Field(None, ge=0)  # None: dilation_fraction of the image diagonal
    dilation_fraction: float = Field(0.02, ge=0.0, le=0.5)
    detector: DetectorConfig = Field(default_factory=DetectorConfig)
    segmentation: SegmentationConfig = Field(default_factory=SegmentationConfig)
    keypoints: MaskerKeypointsConfig = Field(default_factory=MaskerKeypointsConfig)  # the "people" masker's front end

    _check_extensions = field_validator("image_extensions", "video_extensions")(_normalise_extensions)

    def image_suffixes(self) -> set[str]:
        return {"." + e for e in self.image_extensions}

    def video_suffixes(self) -> set[str]:
        return {"." + e for e in self.video_extensions}

    def masker_config(self) -> MaskerConfig:
        return MaskerConfig(
            detector=self.detector,
            segmentation=self.segmentation,
            dilation_px=self.dilation_px,
            dilation_fraction=self.dilation_fraction,
        )
