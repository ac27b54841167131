"""Which stages exist and how to run one: a table of stage modules, each declaring `SPEC` (shared.stage_contract).
Shared by the Celery workers, the API (which stages a request needs) and the command line."""

from __future__ import annotations

import importlib
from collections.abc import Iterable

from pydantic import ValidationError

from services.pipeline.options import PipelineOptions, describe_validation_error
from shared.contracts.jobs import STAGE_ORDER, Stage
from shared.errors import InputError, StageNotAvailable
from shared.stage_contract import StageRun, StageSpec
from shared.store.base import ObjectStore

# Stage -> the module declaring its SPEC, imported only when the stage is looked up (stage code pulls in
# torch, pycolmap, MediaPipe). Stages missing here are refused with a clear error, never faked.
STAGE_MODULES: dict[Stage, str] = {
    Stage.INGEST: "services.ingest.stage",
    Stage.SFM: "services.sfm.stage",
    Stage.NERF: "services.nerf.stage",
    Stage.HUMANS: "services.humans.stage",
    Stage.ANALYTICS: "services.analytics.stage",
}
AVAILABLE_STAGES: tuple[Stage, ...] = tuple(s for s in STAGE_ORDER if s in STAGE_MODULES)


def stage_spec(stage: Stage) -> StageSpec:
    if stage not in STAGE_MODULES:
        raise StageNotAvailable(f"stage {stage.value!r} is not available yet in this build; "
                                f"available: {[s.value for s in AVAILABLE_STAGES]}")
    spec = importlib.import_module(STAGE_MODULES[stage]).SPEC
    if spec.name != stage:
        raise RuntimeError(f"{STAGE_MODULES[stage]}.SPEC is the spec of {spec.name.value!r}, not {stage.value!r}")
    return spec


def parse_stages(names: Iterable[str | Stage]) -> list[Stage]:
    """Validate a requested list of stages: known, built; returned in pipeline order."""
    stages: list[Stage] = []
    for name in names:
        try:
            stage = Stage(name)
        except ValueError as exc:
            raise StageNotAvailable(f"unknown stage {name!r}; stages are {[s.value for s in STAGE_ORDER]}") from exc
        stage_spec(stage)
        if stage not in stages:
            stages.append(stage)
    if not stages:
        raise StageNotAvailable("no stage requested")
    return sorted(stages, key=STAGE_ORDER.index)


def plan_stages(names: Iterable[str | Stage], done_in: ObjectStore | None = None) -> list[Stage]:
    """The stages to run for a request, in pipeline order: the requested ones and, transitively, those they
    require. With `done_in`, a required (not requested) stage is left out, with its own requirements, where that
    store already holds its finished output (`StageSpec.done_key`)."""
    requested = parse_stages(names)
    planned = set(requested)
    todo = list(requested)
    while todo:
        for dep in stage_spec(todo.pop()).requires:
            if dep in planned or (done_in is not None and _finished(dep, done_in)):
                continue
            planned.add(dep)
            todo.append(dep)
    return sorted(planned, key=STAGE_ORDER.index)


def _finished(stage: Stage, store: ObjectStore) -> bool:
    done_key = stage_spec(stage).done_key
    return done_key is not None and store.exists(done_key)


def reads_media(stage: Stage) -> bool:
    """Whether the stage needs the episode's media folder (the others work from the store alone)."""
    return stage_spec(stage).reads_media


def run_stage(stage: Stage, run: StageRun, options: PipelineOptions) -> list[str]:
    """Run one stage with its config (the options' preset, then the user's overrides); returns the artifact keys
    it wrote."""
    spec = stage_spec(stage)
    try:
        conf = spec.make_config(options.overrides(stage), options.preset)
    except ValidationError as exc:
        raise InputError(describe_validation_error(exc, f"options.{stage.value}")) from exc
    artifacts = spec.main(conf, run).artifacts
    undeclared = spec.undeclared(artifacts)
    if undeclared:  # a stage that writes what its SPEC does not say breaks the contract other stages rely on
        raise RuntimeError(f"stage {stage.value} wrote artifacts its SPEC does not declare: {undeclared[:5]}")
    return artifacts
