"""`sitcoms3d demo` end to end on a tiny sitcom episode: every stage runs through the embedded runner, every
figure is scored against the truth, the pictures are drawn; a failing stage is named and what came before kept."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import demo
from shared.synthetic.sitcom import sitcom_config

# minutes on a quiet machine, many more on a loaded one
pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]

# Steps, not seconds, bound the NeRF (as in tests/e2e): a loaded machine must not change what is tested.
TINY = demo.DemoVariant(
    episode=sitcom_config({"n_actors": 2, "n_cameras": 3, "n_shots": 3, "shot_seconds": (1.5, 2.0), "fps": 2.0,
                           "width": 320, "height": 180, "texels_per_m": 150.0}),
    options={"preset": "quick",
             "sfm": {"max_num_features": 4096},
             "nerf": {"data": {"downscale": 4}, "grid_resolution": 32, "heldout_renders": 1, "mesh": False,
                      "video": False, "views": {"max_views": 6}, "checkpoint_sync_s": 0,
                      "trainer": {"max_steps": 60, "time_budget_s": 600, "checkpoint_interval": 30,
                                  "eval_interval": 30, "eval_rays": 1024,
                                  "model": {"field": {"hash_grid": {"num_levels": 8, "log2_table_size": 14,
                                                                    "base_resolution": 8, "max_resolution": 128},
                                                      "density_hidden": 32, "color_hidden": 32, "appearance_dim": 4},
                                            "occupancy": {"resolution": 32, "warmup_steps": 32, "update_every": 8},
                                            "steps_per_diagonal": 128}}}})


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    pytest.importorskip("anny")
    out = tmp_path_factory.mktemp("demo")
    return out, demo.run_demo(out, seed=2, progress=False, variant=TINY)


def test_demo_runs_every_stage_and_scores_it(tiny_demo: tuple[Path, int]) -> None:
    out, code = tiny_demo
    report = json.loads((out / "demo_report.json").read_text())
    assert code == 0 and report["failed"] is None
    score = report["score"]
    cams = score["cameras"]
    assert cams["registered"] == cams["frames"] and cams["median_rotation_deg"] < 1.0
    assert score["set"]["renders"] == 1 and score["set"]["median_relative_depth_error"] is not None
    assert score["detections"]["true_people"] > 0 and score["detections"]["pck_at_0_5"] is not None
    assert score["people"] and score["people"][0]["method"] == "all" and score["people"][0]["matched"] > 0
    assert score["reid"]["shot_changes"] == 2 and 0.0 <= score["reid"]["f1"] <= 1.0
    assert score["heights"] is not None
    apps = score["applications"]  # the analytics stage ran and its figures were scored
    assert apps["gaze_all"]["people"] > 0 and apps["fov_frames"] == cams["registered"]
    nerf_times = [row["figure"] for row in report["nerf_times"]]  # render time beside training time
    assert nerf_times[0].startswith("NeRF training (60 steps") and nerf_times[1].startswith("NeRF held-out renders (1")
    for picture in report["pictures"]:
        assert (out / picture).stat().st_size > 0
    assert (out / "pictures" / "topdown.png").exists() and (out / "pictures" / "nerf_vs_truth.png").exists()
    assert len(list((out / "pictures" / "shots").glob("*.png"))) == 3


def test_a_failing_stage_is_named_and_earlier_artifacts_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys) -> None:
    real = demo.run_embedded

    def sfm_breaks(episode_dir, out_dir, stages, **kwargs):
        if [str(getattr(s, "value", s)) for s in stages] == ["sfm"]:
            raise RuntimeError("the disk caught fire")
        return real(episode_dir, out_dir, stages, **kwargs)

    monkeypatch.setattr(demo, "run_embedded", sfm_breaks)
    small = TINY.model_copy(update={"episode": TINY.episode.model_copy(update={"n_shots": 2})})
    code = demo.run_demo(tmp_path, seed=3, progress=False, variant=small)
    report = json.loads((tmp_path / "demo_report.json").read_text())
    assert code == 1 and report["failed"]["stage"] == "sfm" and "disk caught fire" in report["failed"]["error"]
    assert "stage sfm failed" in capsys.readouterr().out
    assert (tmp_path / "result" / "frames.json").exists()  # the ingest's output kept
    assert report["seconds"]["ingest"] > 0 and "nerf" not in report["seconds"]  # nothing ran after the failure
    assert report["score"]["cameras"]["registered"] == 0 and report["score"]["people"] == []
    assert (tmp_path / "pictures" / "topdown.png").exists()  # the truth is still drawn


def test_report_writes_the_demo_up(tiny_demo: tuple[Path, int], tmp_path: Path) -> None:
    from services.cli.report import write_report

    out, _ = tiny_demo
    md, js = write_report(out, tmp_path / "report")
    text = md.read_text()
    demo_report = json.loads((out / "demo_report.json").read_text())
    assert json.loads(js.read_text())["sitcom_episode"]["score"] == demo_report["score"]
    cams = demo_report["score"]["cameras"]
    assert f"| cameras | frames registered | {cams['registered']} / {cams['frames']} |" in text
    for picture in demo_report["pictures"]:
        assert (md.parent / text.split(f"![{picture}](")[1].split(")")[0]).exists()


def test_report_ablations_rerun_the_humans_stage_on_the_demos_store(tiny_demo: tuple[Path, int],
                                                                     tmp_path: Path) -> None:
    from evaluation.episode.ablations import humans_variants, run_ablations
    from services.cli.report import write_report
    from shared.synthetic.sitcom import load_truth

    out, _ = tiny_demo
    truth = load_truth(out / "truth" / "truth.json")
    before = (out / "result" / "humans" / "humans.json").read_bytes()
    picked = [v for v in humans_variants(truth.width, truth.height) if v.name in ("ours", "uncalibrated")]
    report = run_ablations(out, tmp_path / "ablations", truth,
                           json.loads((out / "demo_report.json").read_text())["options"], picked)
    assert [v.name for v in report.variants] == ["ours", "uncalibrated"]
    assert all(v.failed is None for v in report.variants), [v.failed for v in report.variants]
    ours, uncal = report.variants
    assert ours.monocular is not None and ours.monocular.fits > 0 and ours.reid.shot_changes == 2
    assert ours.options["humans"]["keypoints"]["source"] == "openpose"  # every row on the demo's own 2D
    assert uncal.options["humans"]["multishot"]["mode"] == "uncalibrated"
    assert set(report.reid_baselines) == {"appearance", "2d_position"}
    assert (out / "result" / "humans" / "humans.json").read_bytes() == before  # the demo's store untouched
    md, js = write_report(out, tmp_path, report)
    text = md.read_text()
    assert "| calibrated (ours) |" in text and "| uncalibrated (5000 px focal) |" in text
    assert "| baseline: appearance (no 3D) |" in text
    assert json.loads(js.read_text())["ablations"]["variants"][0]["name"] == "ours"


def test_report_refuses_a_folder_that_is_no_demo(tmp_path: Path, capsys) -> None:
    from services.cli.main import main

    assert main(["report", "--demo", str(tmp_path / "nothing"), "--out", str(tmp_path / "r"), "--quiet"]) == 2
    assert "not a finished demo folder" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
