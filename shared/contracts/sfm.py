"""`sfm/report.json`: what the sfm stage did (also its summary)."""

from __future__ import annotations

from shared.stage_contract import StageSummary


class SfmSummary(StageSummary):
    frames: int
    keyframes: int
    registered: int
    unregistered: list[str]
    points3d: int
    mean_reprojection_error_px: float | None
    matching_strategy: str | None
    used_known_cameras: bool
    timings_s: dict[str, float] = {}
