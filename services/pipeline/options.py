"""The options of an episode's run, typed at the edge: a preset, and per stage overrides validated by that stage's
own Config (unknown keys and wrong values refused). The API's request body, the job record and `sitcoms3d run
--options` all carry this model."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import ValidationError

from services.humans.config import HumansStageConfig
from services.ingest.config import IngestConfig
from services.nerf.config import NerfStageConfig
from services.sfm.config import SfmConfig
from shared.contracts.jobs import Stage
from shared.errors import InputError
from shared.stage_contract import StrictModel

PresetName = Literal["quick", "default", "quality"]  # shared.stage_contract.PRESET_NAMES


class PipelineOptions(StrictModel):
    """`preset` picks every stage's named preset; a stage's field overrides the preset's values key by key."""

    preset: PresetName = "default"
    ingest: IngestConfig | None = None
    sfm: SfmConfig | None = None
    nerf: NerfStageConfig | None = None
    humans: HumansStageConfig | None = None

    def overrides(self, stage: Stage) -> dict[str, Any]:
        """The keys the user set for `stage` (nested), without the defaults their model filled in."""
        conf = getattr(self, stage.value)
        return conf.model_dump(exclude_unset=True) if conf is not None else {}

    def explicit(self) -> dict[str, Any]:
        """What the job record stores: only what the user set, so a later preset or default still applies."""
        return self.model_dump(mode="json", exclude_unset=True)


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
