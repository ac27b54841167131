"""The humans stage under the stage contract, until services/humans/stage.py declares its own SPEC.

TODO(merge): remove this module; the registry's table then names services.humans.stage.
"""

from __future__ import annotations

from services.humans.config import HumansStageConfig
from shared.contracts import artifacts as keys
from shared.contracts.jobs import Stage
from shared.stage_contract import StageRun, StageSpec, StageSummary


def main(conf: HumansStageConfig, run: StageRun) -> StageSummary:
    from services.humans.stage import HumansInputs, main as humans_main

    return humans_main(conf, HumansInputs(episode_dir=run.episode_dir), run.store, run.ctx)


SPEC = StageSpec(
    name=Stage.HUMANS, config=HumansStageConfig, main=main,
    reads=(keys.CAMERAS, keys.FRAMES_INDEX, keys.FRAMES_PREFIX, keys.NERF_DENSITY_GRID),
    writes=(keys.HUMANS_KEYPOINTS, keys.HUMANS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.HUMANS_REPORT,
            keys.HUMANS_MESHES_PREFIX, keys.EXPORT_HUMAN_DATA, keys.EXPORT_HUMAN_PAIRS),
    requires=(Stage.SFM,), reads_media=True,
)
