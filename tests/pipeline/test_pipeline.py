"""The stage registry (a table of stage specs), the dependencies a request expands to, presets and the typed
options model."""

from __future__ import annotations

import dataclasses
import json
import re
import sys
import typing

import pytest
from pydantic import BaseModel

from services.pipeline import registry
from services.pipeline.options import PipelineOptions, PresetName, parse_options
from services.pipeline.registry import AVAILABLE_STAGES, plan_stages, run_stage, stage_spec
from shared.contracts import artifacts as keys
from shared.contracts.jobs import STAGE_ORDER, Stage
from shared.errors import InputError
from shared.stage_context import SilentContext
from shared.stage_contract import PRESET_NAMES, StageRun, StageSpec, StageSummary, StrictModel
from shared.store.local import LocalStore
from tests.conftest import REPO_ROOT

INGEST, SFM, NERF, HUMANS, ANALYTICS = Stage.INGEST, Stage.SFM, Stage.NERF, Stage.HUMANS, Stage.ANALYTICS


def test_every_stage_is_in_the_table_and_declares_its_spec():
    assert AVAILABLE_STAGES == STAGE_ORDER == (INGEST, SFM, NERF, HUMANS, ANALYTICS)
    for stage in AVAILABLE_STAGES:
        spec = stage_spec(stage)
        assert spec.name == stage and set(spec.presets) <= set(PRESET_NAMES)
    assert [s for s in AVAILABLE_STAGES if stage_spec(s).reads_media] == [INGEST, HUMANS]


@pytest.mark.parametrize("stage", [
    INGEST, SFM, NERF, HUMANS, ANALYTICS,
])
def test_stage_configs_refuse_unknown_keys_all_the_way_down(stage):
    config = stage_spec(stage).config
    seen, todo = set(), [config]
    while todo:  # every nested config class too
        model = todo.pop()
        assert issubclass(model, StrictModel), model
        seen.add(model)
        for field in model.model_fields.values():
            for arg in (field.annotation, *typing.get_args(field.annotation)):
                for inner in (arg, *typing.get_args(arg)):
                    if isinstance(inner, type) and issubclass(inner, BaseModel) and inner not in seen:
                        todo.append(inner)


def test_a_request_expands_to_the_stages_it_requires():
    assert plan_stages(["nerf"]) == [INGEST, SFM, NERF]
    assert plan_stages(["humans"]) == [INGEST, SFM, HUMANS]
    assert plan_stages(["humans", "nerf"]) == [INGEST, SFM, NERF, HUMANS]
    assert plan_stages(["analytics"]) == [INGEST, SFM, HUMANS, ANALYTICS]
    assert plan_stages(["ingest"]) == [INGEST]


def test_a_finished_dependency_is_not_run_again_over_the_same_store(tmp_path):
    store = LocalStore(tmp_path)
    assert plan_stages(["nerf"], done_in=store) == [INGEST, SFM, NERF]
    store.put_json(keys.FRAMES_INDEX, {"frames": []})
    assert plan_stages(["nerf"], done_in=store) == [SFM, NERF]
    store.put_json(keys.CAMERAS, {"frames": []})
    assert plan_stages(["nerf"], done_in=store) == [NERF]
    assert plan_stages(["sfm", "nerf"], done_in=store) == [SFM, NERF]  # asked for: it runs
    store.delete(keys.FRAMES_INDEX)
    assert plan_stages(["nerf"], done_in=store) == [NERF]  # sfm is done, so what it needs is not


class ProbeConfig(StrictModel):
    size: int = 1
    label: str = "plain"


def probe_main(conf: ProbeConfig, run: StageRun) -> StageSummary:
    run.store.put_bytes("probe.txt", f"{conf.size} {conf.label}".encode())
    return StageSummary(artifacts=["probe.txt"])


SPEC = StageSpec(name=Stage.NERF, config=ProbeConfig, main=probe_main, writes=("probe.txt",),
                 presets={"quick": {"size": 2}})


def test_run_stage_runs_what_the_table_names_with_the_preset(tmp_path, monkeypatch):
    monkeypatch.setitem(registry.STAGE_MODULES, Stage.NERF, __name__)
    run = StageRun(store=LocalStore(tmp_path), ctx=SilentContext(), work_dir=tmp_path)
    assert run_stage(Stage.NERF, run, PipelineOptions(preset="quick")) == ["probe.txt"]
    assert (tmp_path / "probe.txt").read_text() == "2 plain"
    assert run_stage(Stage.NERF, run, PipelineOptions()) == ["probe.txt"]
    assert (tmp_path / "probe.txt").read_text() == "1 plain"
    monkeypatch.setattr(sys.modules[__name__], "SPEC", dataclasses.replace(SPEC, writes=("other/",)))
    with pytest.raises(RuntimeError, match=r"does not declare: \['probe.txt'\]"):
        run_stage(Stage.NERF, run, PipelineOptions())
    monkeypatch.setitem(registry.STAGE_MODULES, Stage.SFM, __name__)  # a module declaring another stage's spec
    with pytest.raises(RuntimeError, match="spec of 'nerf'"):
        stage_spec(Stage.SFM)


def test_the_options_type_each_stage_by_its_own_config():
    assert typing.get_args(PresetName) == PRESET_NAMES
    for stage in AVAILABLE_STAGES:
        assert stage_spec(stage).config in typing.get_args(PipelineOptions.model_fields[stage.value].annotation)
    assert set(PipelineOptions.model_fields) == {"preset", *(s.value for s in Stage)}


def test_the_options_keep_only_what_the_user_set():
    options = parse_options('{"preset": "quick", "nerf": {"trainer": {"max_steps": 50}}}')
    assert options.explicit() == {"preset": "quick", "nerf": {"trainer": {"max_steps": 50}}}
    assert options.overrides(NERF) == {"trainer": {"max_steps": 50}} and options.overrides(SFM) == {}
    conf = stage_spec(NERF).make_config(options.overrides(NERF), options.preset)
    assert conf.trainer.max_steps == 50 and conf.trainer.time_budget_s == 600.0  # the preset's cap still applies


def test_one_fit_key_keeps_the_presets_fit_and_only_it_is_stored():
    """A stage model that fills a partial section with its defaults (humans' `fit`) must not turn them into
    overrides: the preset's fit stages still apply, and the record stores only what the user wrote."""
    written = {"preset": "quick", "humans": {"monocular": {"fit": {"solver": "adam"}}}}
    for options in (parse_options(json.dumps(written)), parse_options(written)):
        assert options.explicit() == written
        assert parse_options(options.explicit()).explicit() == written  # as the worker reads the record back
        conf = stage_spec(HUMANS).make_config(options.overrides(HUMANS), options.preset)
        quick = stage_spec(HUMANS).make_config(preset="quick")
        assert conf.monocular.fit.solver == "adam" and conf.monocular.fit.stages == quick.monocular.fit.stages
        assert conf.monocular.fit.weights == quick.monocular.fit.weights and conf.multishot == quick.multishot


def test_an_unknown_key_is_refused_naming_it():
    with pytest.raises(InputError, match=r"options\.nerf\.trainer\.max_stepz: Extra inputs"):
        parse_options({"nerf": {"trainer": {"max_stepz": 3}}})
    with pytest.raises(InputError, match=r"options\.sfm\.matching\.strategy: .*'nearest'"):
        parse_options({"sfm": {"matching": {"strategy": "nearest"}}})


def test_the_default_preset_is_the_configs_defaults_and_keeps_them_under_an_override():
    for stage in AVAILABLE_STAGES:
        spec = stage_spec(stage)
        assert spec.make_config() == spec.config()
    nerf = stage_spec(NERF)
    # a nested override replaces the nested default model: the preset carries the stage's own nested defaults
    conf = nerf.make_config({"data": {"use_masks": False}, "trainer": {"max_steps": 10}})
    assert conf.data.downscale == 4.0 and conf.data.use_masks is False
    assert conf.trainer.time_budget_s == 3600.0 and conf.trainer.max_steps == 10


def readme_presets() -> dict[tuple[str, str], dict]:
    """The README's preset table: (stage, preset) -> the overrides it documents."""
    text = (REPO_ROOT / "README.md").read_text()
    section = text.split("### Presets", 1)[1].split("\n#", 1)[0]
    rows = re.findall(r"^\| `(\w+)` \| `(\w+)` \| `(\{.*?\})` \|", section, re.M)
    return {(stage, preset): json.loads(overrides) for stage, preset, overrides in rows}


def test_presets_are_what_the_readme_documents():
    documented = readme_presets()
    declared = {(s.value, name): dict(overrides) for s in AVAILABLE_STAGES
                for name, overrides in stage_spec(s).presets.items()}
    assert documented == declared
    sfm, nerf, ingest = stage_spec(SFM), stage_spec(NERF), stage_spec(INGEST)
    assert sfm.make_config(preset="quick").max_num_features == 4096
    assert sfm.make_config(preset="quality").max_image_size == 3200
    quick = nerf.make_config(preset="quick")
    assert (quick.data.downscale, quick.trainer.max_steps, quick.trainer.time_budget_s, quick.grid_resolution) == (
        8.0, 1000, 600.0, 64)
    assert nerf.make_config(preset="quality").trainer.max_steps == 20000
    assert ingest.make_config(preset="quick").sample_fps == 0.25
