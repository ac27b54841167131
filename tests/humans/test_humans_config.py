"""The humans stage's options: unknown keys refused at every level, presets, partial sections, a torch-free import."""

from __future__ import annotations

import subprocess
import sys

import pytest
from pydantic import ValidationError

from services.humans.config import HumansStageConfig
from services.humans.fit.config import MonocularConfig, MultiShotConfig
from shared.stage_contract import PRESET_NAMES


@pytest.mark.parametrize("options, key", [
    ({"keypoint": "openpose"}, "keypoint"),
    ({"keypoints": {"sorce": "openpose"}}, "sorce"),
    ({"keypoints": {"detector": {"score": 0.3}}}, "score"),
    ({"keypoints": {"blazepose": {"parse": {"min_conf": 0.1}}}}, "min_conf"),
    ({"multishot": {"n_yaws": 2}}, "n_yaws"),
    ({"monocular": {"fit": {"weights": {"reproj_sigma": 0.1}}}}, "reproj_sigma"),
    ({"monocular": {"fit": {"stages": [{"iters": 3, "frees": ["root"]}]}}}, "frees"),
    ({"multishot": {"fit": {"prior": {"height_mean": 1.8}}}}, "height_mean"),
    ({"tracker": {"gap": 2}}, "gap"),
    ({"structure": {"step": 0.1}}, "step"),
])
def test_unknown_option_keys_are_refused(options, key):
    with pytest.raises(ValidationError, match=rf"{key}\s+Extra inputs are not permitted"):
        HumansStageConfig.model_validate(options)


def test_keypoint_source_shorthand_and_bad_values():
    assert HumansStageConfig.model_validate({"keypoints": "coco"}).keypoints.source == "coco"
    assert HumansStageConfig().keypoints.source == "detect"
    with pytest.raises(ValidationError, match="source"):
        HumansStageConfig.model_validate({"keypoints": "openpse"})
    with pytest.raises(ValidationError, match="no_match_threshold"):
        HumansStageConfig.model_validate({"no_match_threshold": -1})


def test_a_partial_fit_section_keeps_that_fits_own_defaults():
    conf = HumansStageConfig.model_validate({"monocular": {"fit": {"lm_damping": 0.01}}, "multishot": {"fit": {"solver": "adam"}}})
    assert conf.monocular.fit.lm_damping == 0.01
    assert conf.monocular.fit.weights == MonocularConfig().fit.weights  # the tuned monocular weights, not FitWeights()
    assert conf.monocular.fit.stages == MonocularConfig().fit.stages
    assert conf.multishot.fit.solver == "adam" and conf.multishot.fit.stages == MultiShotConfig().fit.stages


def test_presets_scale_the_work():
    from services.humans.stage import SPEC

    assert set(SPEC.presets) == set(PRESET_NAMES)
    confs = {name: SPEC.make_config(preset=name) for name in PRESET_NAMES}
    assert confs["default"] == HumansStageConfig()
    iters = {n: sum(s.iters for s in c.monocular.fit.stages) + sum(s.iters for s in c.multishot.fit.stages) for n, c in confs.items()}
    assert iters["quick"] < iters["default"] < iters["quality"]
    assert confs["quick"].monocular.n_yaw < confs["default"].monocular.n_yaw < confs["quality"].monocular.n_yaw
    for c in confs.values():  # presets change the work, not the tuned energies
        assert c.monocular.fit.weights == MonocularConfig().fit.weights
    assert SPEC.make_config({"keypoints": "openpose"}, preset="quick").keypoints.source == "openpose"


def test_config_import_pulls_no_torch():
    code = "import sys, services.humans.config; print(sorted(m for m in ('torch', 'mediapipe') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
