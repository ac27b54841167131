"""The options of an episode's run, typed at the edge: a preset, and per stage overrides validated by that stage's
own Config (unknown keys and wrong values refused). The API's request body, the job record and `sitcoms3d run
--options` all carry this model."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, PrivateAttr, ValidationError, ValidatorFunctionWrapHandler, model_validator
from pydantic_core import to_jsonable_python

from services.analytics.config import AnalyticsConfig
from services.humans.config import HumansStageConfig
from services.ingest.config import IngestConfig
from services.nerf.config import NerfStageConfig
from services.sfm.config import SfmConfig
from shared.contracts.jobs import Stage
from shared.errors import InputError
from shared.stage_contract import PresetName, StrictModel



class PipelineOptions(StrictModel):
    """`preset` picks every stage's named preset; a stage's field overrides the preset's values key by key."""

    preset: PresetName = "default"
    ingest: IngestConfig | None = None
    sfm: SfmConfig | None = None
    nerf: NerfStageConfig | None = None
    humans: HumansStageConfig | None = None
    analytics: AnalyticsConfig | None = None
    # Each stage's section as the user wrote it (validated above by the stage's model). Kept raw because a
    # stage model's before-validators may fill in defaults (humans' partial `fit`), which `exclude_unset`
    # would then count as set: they would override the preset's values and be stored with the record.
    _written: dict[str, Any] = PrivateAttr(default_factory=dict)

    @model_validator(mode="wrap")
    @classmethod
    def _keep_what_was_written(cls, data: Any, handler: ValidatorFunctionWrapHandler) -> "PipelineOptions":
        options = handler(data)
        if isinstance(data, Mapping):
            options._written = {s.value: _as_written(data[s.value]) for s in Stage if data.get(s.value) is not None}
        return options

    def overrides(self, stage: Stage) -> dict[str, Any]:
        """The keys the user set for `stage` (nested), without the defaults their model filled in."""
        return dict(self._written.get(stage.value, {}))

    def explicit(self) -> dict[str, Any]:
        """What the job record stores: only what the user set, so a later preset or default still applies."""
        preset = {"preset": self.preset} if "preset" in self.model_fields_set else {}
        return {**preset, **to_jsonable_python(self._written)}


def _as_written(section: Any) -> dict[str, Any]:
    """A stage section as given: a mapping as is, a config model (from Python callers) by the keys set on it."""
    return section.model_dump(exclude_unset=True) if isinstance(section, BaseModel) else dict(section)


def describe_validation_error(exc: ValidationError, prefix: str = "") -> str:
    """Every problem, each naming its key: `options.sfm.max_image_sizee: Extra inputs are not permitted`."""
    problems = []
    for err in exc.errors():
        where = ".".join(str(part) for part in (prefix, *err["loc"]) if part != "")
        got = "" if err["type"] in ("extra_forbidden", "missing", "json_invalid") else f" (got {_short(err['input'])})"
        problems.append(f"{where}: {err['msg']}{got}" if where else f"{err['msg']}{got}")
    return "; ".join(problems)


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def parse_options(raw: str | bytes | dict[str, Any] | None) -> PipelineOptions:
    """Options from JSON text or a decoded object; InputError naming each bad key."""
    try:
        if raw is None or raw == "" or raw == b"":
            return PipelineOptions()
        if isinstance(raw, (str, bytes)):
            return PipelineOptions.model_validate_json(raw)
        return PipelineOptions.model_validate(raw)
    except ValidationError as exc:
        raise InputError(f"invalid options: {describe_validation_error(exc, 'options')}") from exc
