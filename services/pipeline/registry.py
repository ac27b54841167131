"""Which stages exist, and how to run one. Shared by the Celery workers and the command line."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import STAGE_ORDER, Stage
from shared.errors import StageNotAvailable
from shared.stage_context import StageContext
from shared.store.base import ObjectStore

# Stages that are built. Others are refused with a clear error, never faked.
AVAILABLE_STAGES: tuple[Stage, ...] = (Stage.SFM, Stage.NERF, Stage.HUMANS)
# Stages that read the episode's media folder (humans only for precomputed detections); the others work from the
# store alone, so a worker need not download an uploaded or S3 episode for them.
STAGES_READING_MEDIA: frozenset[Stage] = frozenset({Stage.SFM, Stage.HUMANS})


@dataclass
class StageRun:
    episode_dir: Path | None  # local folder with the episode's media (the SfM stage reads it)
    store: ObjectStore  # the episode's artifacts, relative keys
    ctx: StageContext
    options: dict = field(default_factory=dict)  # per-stage configuration overrides, e.g. {"sfm": {"max_image_size": 1200}}
    known_cameras: CamerasFile | None = None
    work_dir: Path | None = None


def parse_stages(names: list[str] | list[Stage]) -> list[Stage]:
    """Validate a requested list of stages: known, built, and in pipeline order."""
    stages = []
    for name in names:
        try:
            stage = Stage(name)
        except ValueError as exc:
            raise StageNotAvailable(f"unknown stage {name!r}; stages are {[s.value for s in STAGE_ORDER]}") from exc
        if stage not in AVAILABLE_STAGES:
            raise StageNotAvailable(f"stage {stage.value!r} is not available yet in this build; "
                                    f"available: {[s.value for s in AVAILABLE_STAGES]}")
        if stage not in stages:
            stages.append(stage)
    if not stages:
        raise StageNotAvailable("no stage requested")
    return sorted(stages, key=STAGE_ORDER.index)


def run_stage(stage: Stage, run: StageRun) -> list[str]:
    """Run one stage; returns the artifact keys it wrote."""
    if stage == Stage.SFM:
        from services.sfm.stage import SfmInputs, SfmStageConfig, main

        if run.episode_dir is None:
            raise StageNotAvailable("the SfM stage needs the episode's media folder")
        conf = SfmStageConfig.model_validate(run.options.get("sfm", {}))
        summary = main(conf, SfmInputs(episode_dir=run.episode_dir, known_cameras=run.known_cameras),
                       run.store, run.ctx, run.work_dir)
        return summary.artifacts
    if stage == Stage.NERF:
        from services.nerf.stage import NerfStageConfig, main as nerf_main

        conf = NerfStageConfig.model_validate(run.options.get("nerf", {}))
        return nerf_main(conf, run.store, run.ctx, run.work_dir).artifacts
    if stage == Stage.HUMANS:
        from services.humans.stage import HumansInputs, HumansStageConfig, main as humans_main

        conf = HumansStageConfig.model_validate(run.options.get("humans", {}))
        return humans_main(conf, HumansInputs(episode_dir=run.episode_dir), run.store, run.ctx).artifacts
    raise StageNotAvailable(f"stage {stage.value!r} is not available yet in this build")
