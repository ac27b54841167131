"""`sitcoms3d edit` and `sitcoms3d orbit-people` on a run folder holding a tiny trained NeRF: results, and exit 2
with a clear message on bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from services.cli.main import main
from shared.contracts import artifacts as keys
from tests.api.test_api_edit import stage_edit_inputs
from tests.api.test_api_scene import trained  # noqa: F401


@pytest.fixture
def run_dir(tmp_path, trained):  # noqa: F811
    run = tmp_path / "run"
    stage_edit_inputs(run, trained[1], trained[0])
    return run, trained[0]


def test_edit_inserts_a_box_and_orbit_people_writes_a_video(run_dir, tmp_path):
    run, scene = run_dir
    name = scene.train_names[3]
    c2w = np.asarray(scene.cameras.by_name()[name].camtoworld)
    depth = float(scene.depths[name][20, 20])
    at = ",".join(f"{v:.5f}" for v in c2w[:3, 3] + 0.4 * depth * c2w[:3, 2])
    out = tmp_path / "edited.png"
    assert main(["edit", str(run), "--frame", name, "--insert", "box", "--at", at, "--scale", f"{0.15 * depth}",
                 "--colour", "0,0,255", "--out", str(out)]) == 0
    edited = cv2.imread(str(out)).astype(int)
    frame = cv2.cvtColor(scene.images[name], cv2.COLOR_RGB2BGR).astype(int)
    assert edited.shape == frame.shape and edited[20, 20, 0] > edited[20, 20, 2] + 50  # blue (BGR) at the centre
    assert np.array_equal(edited[:3], frame[:3])
    video = tmp_path / "orbit.mp4"
    assert main(["orbit-people", str(run), "--frame", name, "--frames", "2", "--width", "16", "--out", str(video)]) == 0
    assert video.stat().st_size > 0


def test_bad_edit_options_exit_2_with_a_message(run_dir, tmp_path, capsys):
    run, scene = run_dir
    name = scene.train_names[3]
    out = str(tmp_path / "x.png")
    junk = tmp_path / "junk.obj"
    junk.write_text("this is not a mesh\n")
    cases = [
        (["--remove-track", "0", "--insert", "box", "--at", "0,0,0"], "exactly one"),
        ([], "exactly one"),
        (["--insert", "box"], "--at"),
        (["--insert", "box", "--at", "0,nan,0"], "position"),
        (["--insert", "teapot", "--at", "0,0,0"], "teapot"),
        (["--insert", str(junk), "--at", "0,0,0"], "OBJ"),
        (["--remove-track", "3"], "track 3"),
        (["--insert", "box", "--at", "0,0,0", "--unit", "m"], "world_scale"),
    ]
    for extra, words in cases:
        assert main(["edit", str(run), "--frame", name, *extra, "--out", out]) == 2, extra
        assert words in capsys.readouterr().err, extra
    assert main(["edit", str(run), "--frame", "nope.png", "--remove-track", "0", "--out", out]) == 2
    assert "nope.png" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["edit", str(run), "--frame", name, "--insert", "box", "--at", "1,2", "--out", out])
    assert exc.value.code == 2
    (run / keys.HUMANS).unlink()
    assert main(["edit", str(run), "--frame", name, "--remove-track", "0", "--out", out]) == 2
    assert "humans stage" in capsys.readouterr().err
