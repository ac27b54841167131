"""The ingest stage: the episode's media folder → the frames every later stage works on.

Writes `frames/…` and `masks/…` (255 = person), then `frames.json` (sitcoms3d.frames/v1) last: its presence means
the stage finished. The only stage besides humans' precomputed detections that reads the media folder.
"""

from __future__ import annotations

from services.ingest.config import IngestConfig
from services.ingest.run import ingest_episode
from shared.contracts import artifacts as keys
from shared.contracts.frames import FrameRole
from shared.contracts.jobs import Stage
from shared.errors import StageNotAvailable
from shared.stage_context import ScaledContext, raise_if_cancelled
from shared.stage_contract import StageRun, StageSpec, StageSummary


class IngestSummary(StageSummary):
    frames: int
    keyframes: int
    shots: int
    masked: int  # frames with a person mask


def main(conf: IngestConfig, run: StageRun) -> IngestSummary:
    if run.episode_dir is None:
        raise StageNotAvailable("the ingest stage needs the episode's media folder")
    frames_dir, masks_dir = run.work_dir / "frames", run.work_dir / "masks"
    index = ingest_episode(run.episode_dir, conf, frames_dir, masks_dir, ScaledContext(run.ctx, 0.0, 0.9))
    raise_if_cancelled(run.ctx)
    run.ctx.progress(0.9, f"storing {len(index.frames)} frames and masks")
    written = run.store.put_tree(keys.FRAMES_PREFIX.rstrip("/"), frames_dir)
    written += run.store.put_tree(keys.MASKS_PREFIX.rstrip("/"), masks_dir)
    run.store.put_json(keys.FRAMES_INDEX, index)
    return IngestSummary(
        frames=len(index.frames), keyframes=sum(f.role == FrameRole.KEYFRAME for f in index.frames),
        shots=len({f.shot for f in index.frames}), masked=sum(f.mask_name is not None for f in index.frames),
        artifacts=sorted(written + [keys.FRAMES_INDEX]))


PRESETS = {
    "quick": {"sample_fps": 0.25, "max_long_side": 1280},
    "default": {},
    "quality": {"sample_fps": 1.0},
}

SPEC = StageSpec(
    name=Stage.INGEST, config=IngestConfig, main=main, reads=(),
    writes=(keys.FRAMES_PREFIX, keys.MASKS_PREFIX, keys.FRAMES_INDEX), reads_media=True,
    done_key=keys.FRAMES_INDEX, presets=PRESETS,
)
