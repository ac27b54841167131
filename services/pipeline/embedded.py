"""The embedded default: run stages in this process with a local-folder store and no Redis."""

from __future__ import annotations

import sys
from pathlib import Path

from tqdm import tqdm

from services.pipeline.registry import StageRun, parse_stages, run_stage
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import Stage
from shared.errors import InputError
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


def run_embedded(episode_dir: Path, out_dir: Path, stages: list[str], cameras: Path | None = None,
                 options: dict | None = None, progress: bool = True) -> dict[str, list[str]]:
    """Runs the requested stages in order; returns the artifacts each wrote (keys relative to out_dir)."""
    store = LocalStore(out_dir)
    known = load_cameras_file(cameras) if cameras else None
    written: dict[str, list[str]] = {}
    for stage in parse_stages(stages):
        ctx = ProgressBarContext(stage, progress)
        try:
            written[stage.value] = run_stage(stage, StageRun(
                episode_dir=Path(episode_dir), store=store, ctx=ctx, options=options or {}, known_cameras=known))
            ctx.progress(1.0, "done")
        finally:
            ctx.close()
    return written
