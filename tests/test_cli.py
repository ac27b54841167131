"""The command line as a user runs it."""

from __future__ import annotations

import subprocess
import sys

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


def test_nerf_without_cameras_says_what_is_missing(tmp_path):
    (tmp_path / "ep").mkdir()
    r = run_cli("run", str(tmp_path / "ep"), "--out", str(tmp_path / "out"), "--stages", "nerf", "--quiet")
    assert r.returncode == 2 and "error [missing_artifact]" in r.stderr and "cameras.json" in r.stderr


def test_run_writes_cameras_from_known_cameras(tmp_path, synthetic_episode):
    cams = tmp_path / "cams.json"
    cams.write_text(synthetic_episode.cameras.to_json())
    r = run_cli("run", str(synthetic_episode.root), "--out", str(tmp_path / "out"), "--cameras", str(cams))
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "cameras.json").is_file() and "cameras:" in r.stdout
    assert "sfm:" in r.stderr  # the progress bar
