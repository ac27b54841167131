"""The contract every pipeline stage follows, in the style of hloc's `main(conf, …)` modules.

A stage module (`services/<stage>/stage.py`) declares at module level

    SPEC = StageSpec(name=Stage.X, config=XConfig, main=main, reads=(…), writes=(…), requires=(…))

and `def main(conf: XConfig, run: StageRun) -> XSummary`. Its `Config` derives from `StrictModel`, so an
unknown or misspelt option is refused instead of silently ignored; named presets (`quick`, `default`,
`quality`) are partial overrides of the defaults. The registry (services/pipeline/registry.py) is a table
of these specs; the Celery worker and the command line are thin adapters that build a `StageRun`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, Literal, TypeVar, get_args

from pydantic import BaseModel, ConfigDict

from shared.contracts.jobs import Stage
from shared.stage_context import StageContext
from shared.store.base import ObjectStore

PresetName = Literal["quick", "default", "quality"]
PRESET_NAMES: tuple[str, ...] = get_args(PresetName)


class StrictModel(BaseModel):
    """Base of every stage config and option body: unknown keys are an error, not ignored."""

    model_config = ConfigDict(extra="forbid")


class StageSummary(StrictModel):
    """What a stage returns; stages extend it with their own counts."""

    artifacts: list[str]


@dataclass(frozen=True)
class StageRun:
    """Everything a stage may use while it runs: artifacts move only through `store`."""

    store: ObjectStore  # the episode's artifacts, relative keys: inputs are read and outputs written here
    ctx: StageContext  # progress, warnings, cancellation
    work_dir: Path  # scratch space owned by this run, removed by the runner afterwards
    episode_dir: Path | None = None  # the episode's media folder; only for stages with reads_media=True


C = TypeVar("C", bound=StrictModel)


@dataclass(frozen=True)
class StageSpec(Generic[C]):
    name: Stage
    config: type[C]
    main: Callable[[C, StageRun], StageSummary]
    reads: tuple[str, ...] = ()  # artifact keys (or prefixes ending in "/") it needs in the store
    writes: tuple[str, ...] = ()  # artifact keys (or prefixes) it may write
    requires: tuple[Stage, ...] = ()  # stages that must have run before it (added to a request that omits them)
    reads_media: bool = False  # needs StageRun.episode_dir
    # The artifact the stage writes last: where the store holds it, the stage finished there, and a request that
    # needs the stage only as a dependency skips it (the command line over an existing output folder).
    done_key: str | None = None
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # name -> partial overrides

    def undeclared(self, artifacts: list[str]) -> list[str]:
        """The keys among `artifacts` that `writes` declares neither as a key nor under a prefix ending in "/"."""
        return [a for a in artifacts if not any(a == w or (w.endswith("/") and a.startswith(w)) for w in self.writes)]

    def make_config(self, overrides: Mapping[str, Any] | None = None, preset: str = "default") -> C:
        """The preset's values with `overrides` merged on top (nested dicts merged key by key), validated."""
        if preset not in PRESET_NAMES:
            raise ValueError(f"unknown preset {preset!r}; presets are {list(PRESET_NAMES)}")
        return self.config.model_validate(deep_merge(self.presets.get(preset, {}), overrides or {}))


def deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = value
    return out
