"""The command line as a user runs it."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import REPO_ROOT


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli.main", *args], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=300)


def test_bad_input_exits_2_with_a_typed_message(tmp_path):
    (tmp_path / "empty").mkdir()
    r = run_cli("run", str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--quiet")
    assert r.returncode == 2 and "error [empty_episode]" in r.stderr
    r = run_cli("run", str(tmp_path / "empty"), "--out", str(tmp_path / "out"), "--stages", "sfm,gaze")
    assert r.returncode == 2 and "error [stage_not_available]" in r.stderr and "gaze" in r.stderr


def test_nerf_runs_the_stages_it_requires_first(tmp_path):
    (tmp_path / "ep").mkdir()
    r = run_cli("run", str(tmp_path / "ep"), "--out", str(tmp_path / "out"), "--stages", "nerf", "--quiet")
    assert r.returncode == 2 and "error [empty_episode]" in r.stderr  # from ingest, which nerf needs (via sfm)


@pytest.mark.parametrize("options,key", [
    ('{"ingest": {"sample_fpz": 1}}', "options.ingest.sample_fpz"),
    ('{"sfm": {"max_image_size": 10}}', "options.sfm.max_image_size"),  # below its minimum of 64
    ('{"nerf": {"trainer": {"max_stepz": 1}}}', "options.nerf.trainer.max_stepz"),
    ('{"humans": {"body_model": "mannequin"}}', "options.humans.body_model"),
    ('{"analytics": {"gaze": {"head_tolerance_deg": 200}}}', "options.analytics.gaze.head_tolerance_deg"),
    ('{"preset": "fastest"}', "options.preset"),
    ('{"sfm": ', "options"),  # not JSON
])
def test_a_wrong_option_exits_2_naming_its_key(tmp_path, synthetic_episode, options, key):
    out = tmp_path / "out"
    r = run_cli("run", str(synthetic_episode.root), "--out", str(out), "--stages", "humans", "--quiet",
                "--options", options)
    assert r.returncode == 2 and "error [invalid_input]" in r.stderr and key in r.stderr, r.stderr
    assert not out.exists()  # refused before any stage ran


def test_run_writes_cameras_from_known_cameras(tmp_path, synthetic_episode):
    cams = tmp_path / "cams.json"
    cams.write_text(synthetic_episode.cameras.to_json())
    r = run_cli("run", str(synthetic_episode.root), "--out", str(tmp_path / "out"), "--cameras", str(cams))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "cameras.json").is_file() and "cameras:" in r.stdout
    assert "sfm:" in r.stderr  # the progress bar
    assert (tmp_path / "out" / "known_cameras.json").is_file()  # the cameras reached the stage through the store
