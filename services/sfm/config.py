"""Configuration of the structure-from-motion stage (light: the API validates options with it)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from shared.stage_contract import StrictModel


class MatchingConfig(StrictModel):
    # "auto": exhaustive up to `exhaustive_max_images` keyframes, else retrieval (VLAD) + sequential neighbours.
    strategy: Literal["auto", "exhaustive", "retrieval"] = "auto"
    exhaustive_max_images: int = Field(150, ge=2)
    retrieval_neighbours: int = Field(20, ge=1)
    sequential_overlap: int = Field(5, ge=0)
    # Each inside-shot sample is matched to this many keyframes (its own shot's first, then by retrieval rank).
    registration_neighbours: int = Field(8, ge=1)
    max_ratio: float = 0.8
    max_num_matches: int = 32768


# COLMAP camera models offered (one camera per frame either way: TV cameras zoom). SIMPLE_RADIAL adds one
# radial coefficient k1 (OpenCV's k1), written to cameras.json's `distortion`.
CameraModel = Literal["SIMPLE_PINHOLE", "SIMPLE_RADIAL"]


class SfmConfig(StrictModel):
    """The sfm stage's options (episode option key "sfm")."""

    camera_model: CameraModel = "SIMPLE_PINHOLE"

    max_image_size: int = Field(1600, ge=64)  # SIFT runs on images downscaled to this long side
    max_num_features: int = Field(8192, ge=256)
    use_masks: bool = True
    matching: MatchingConfig = MatchingConfig()
    min_model_size: int = Field(3, ge=2)
    num_threads: int = -1  # -1: all cores
    # Mapping on one thread, SIFT extraction in runs of one thread each (merged in order), and every RANSAC seeded
    # with `random_seed`, so the same frames and options give the same cameras: COLMAP's own threads number the images
    # and sum Ceres's terms as thread scheduling goes (the same 66 film frames registered 13 and then 9). Matching
    # runs on `num_threads` either way (each pair on its own, seeded). False: `num_threads` everywhere, faster, not
    # repeatable.
    deterministic: bool = True
    # A frame whose mean reprojection error exceeds this is reported, not dropped.
    max_mean_reprojection_px: float = 4.0
    random_seed: int = 0
