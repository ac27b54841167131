"""The embedded default: run stages in this process with a local-folder store and no Redis."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

from services.pipeline.options import PipelineOptions, parse_options
from services.pipeline.registry import plan_stages, reads_media, run_stage
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import Stage
from shared.errors import InputError
from shared.stage_contract import StageRun
from shared.store.local import LocalStore


class ProgressBarContext:
    """StageContext for the command line: a tqdm bar per stage; warnings printed and kept."""

    def __init__(self, stage: Stage, enabled: bool = True) -> None:
        self.bar = tqdm(total=1000, desc=stage.value, disable=not enabled, file=sys.stderr,
                        bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed} {postfix}")
        self.warnings: list[str] = []

    def progress(self, fraction: float, message: str) -> None:
        self.bar.n = int(1000 * min(max(fraction, 0.0), 1.0))
        self.bar.set_postfix_str(message[:60], refresh=True)

    def warn(self, message: str) -> None:
        self.warnings.append(message)
        tqdm.write(f"warning: {message}", file=sys.stderr)

    def cancelled(self) -> bool:
        return False

    def close(self) -> None:
        self.bar.close()


def load_cameras_file(path: Path) -> CamerasFile:
    try:
        return CamerasFile.model_validate_json(Path(path).read_text())
    except FileNotFoundError as exc:
        raise InputError(f"no cameras file {path}") from exc
    except ValueError as exc:
        raise InputError(f"{path} is not a sitcoms3d.cameras/v1 document: {exc}") from exc


def run_embedded(episode_dir: Path, out_dir: Path, stages: list[str | Stage], cameras: Path | None = None,
                 options: PipelineOptions | dict | str | None = None, progress: bool = True) -> dict[str, list[str]]:
    """Runs the requested stages and those they require, in order, over the local store `out_dir`; a required
    stage whose output is already there is not run again. `cameras`: known cameras, stored as known_cameras.json
    for the sfm stage (which then runs). Returns the artifacts each stage wrote (keys relative to out_dir)."""
    opts = options if isinstance(options, PipelineOptions) else parse_options(options)
    store = LocalStore(out_dir)
    plan = plan_stages([*stages, Stage.SFM] if cameras is not None else stages, done_in=store)
    if cameras is not None:
        store.put_json(keys.KNOWN_CAMERAS, load_cameras_file(cameras))
    elif Stage.SFM in plan and store.exists(keys.KNOWN_CAMERAS):
        store.delete(keys.KNOWN_CAMERAS)  # an earlier run's --cameras: this run reconstructs
    written: dict[str, list[str]] = {}
    for stage in plan:
        ctx = ProgressBarContext(stage, progress)
        try:
            with tempfile.TemporaryDirectory(prefix=f"sitcoms3d-{stage.value}-") as work:
                run = StageRun(store=store, ctx=ctx, work_dir=Path(work),
                               episode_dir=Path(episode_dir) if reads_media(stage) else None)
                written[stage.value] = run_stage(stage, run, opts)
            ctx.progress(1.0, "done")
        finally:
            ctx.close()
    return written
