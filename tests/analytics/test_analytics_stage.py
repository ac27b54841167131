"""The analytics stage end to end on a small store: two shots of posed actors across a cut, through the stage's
SPEC and a real LocalStore; its documents, plots and errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.analytics import stage as analytics_stage
from services.pipeline.registry import stage_spec
from shared.contracts import artifacts as keys
from shared.contracts.analytics import AnalyticsFile, GazeFile
from shared.contracts.humans import WorldScale
from shared.contracts.jobs import Stage
from shared.errors import InputError, MissingArtifact
from shared.stage_context import SilentContext
from shared.stage_contract import StageRun
from shared.store.local import LocalStore
from tests.analytics.scenes import camera_frame, cameras_file, fit_of, humans_file, standing


@pytest.fixture(scope="module")
def episode(cast, actors):
    a = standing(cast, actors[0], -1.0, 0.0, None, yaw=0.0)
    b = standing(cast, actors[1], 1.0, 0.2, a.head)
    looker = standing(cast, actors[0], -1.0, 0.0, b.head)
    frames, fits = [], []
    for k in range(4):  # a wide shot panning 1 degree a frame, then a close reverse shot
        turn = Rotation.from_euler("z", k, degrees=True).as_matrix()
        target = np.array([0.0, -5.0, 1.5]) + turn @ np.array([0.0, 5.5, -0.3])
        frames.append(camera_frame(f"w{k}", [0.0, -5.0, 1.5], target, shot="wide", time_s=0.5 * k))
    for k in range(2):
        frames.append(camera_frame(f"r{k}", [-2.0, -0.3, 1.6], b.head, focal=600.0, shot="reverse",
                                   time_s=2.0 + 0.5 * k))
    for f in frames:
        people = [fit_of(looker, 0, f, 0)] if f.shot == "wide" else []
        fits.append((f, people + [fit_of(b, 1, f, len(people))]))
    humans = humans_file(fits).model_copy(update={"world_scale": WorldScale(metres_per_unit=1.0,
                                                                            source="supplied_metric")})
    return humans, cameras_file(frames), looker, b


def run_in(tmp_path, humans, cameras) -> StageRun:
    tmp_path.mkdir(parents=True, exist_ok=True)
    store = LocalStore(tmp_path / "store")
    if humans is not None:
        store.put_json(keys.HUMANS, humans)
    if cameras is not None:
        store.put_json(keys.CAMERAS, cameras)
    work = tmp_path / "work"
    work.mkdir()
    return StageRun(store=store, ctx=SilentContext(), work_dir=work)


def test_the_stage_writes_gaze_numbers_and_plots(tmp_path, episode, body):
    humans, cameras, looker, target = episode
    spec = stage_spec(Stage.ANALYTICS)
    assert spec.requires == (Stage.HUMANS,) and spec.done_key == keys.ANALYTICS
    run = run_in(tmp_path, humans, cameras)
    summary = analytics_stage.main(spec.make_config(), run, body=body)
    assert not spec.undeclared(summary.artifacts)
    gaze = run.store.get_model(keys.ANALYTICS_GAZE, GazeFile)
    doc = run.store.get_model(keys.ANALYTICS, AnalyticsFile)
    assert gaze.units == doc.units == "m"
    assert [p.target.track_id for p in gaze.frame("w0").people if p.track_id == 0] == [1]
    assert [(c.frame_a, c.frame_b, c.lands_on_track) for c in gaze.shot_changes if c.track_id == 0] == \
        [("w3", "r0", 1)]
    # in the reverse shot the person looked at is alone: the looker, off screen, is where the wide shot last saw them
    off = gaze.frame("r0").people[0].target
    assert (off.kind, off.track_id, off.seen_in) == ("person", 0, "w3")
    wide, reverse = doc.shots
    assert (wide.shot, wide.frames, wide.seconds, reverse.frames) == ("wide", 4, 2.0, 2)
    assert "pan" in wide.movement and reverse.movement == ["static"]
    assert wide.pan_deg == pytest.approx(3.0, abs=1e-3) and abs(wide.tilt_deg) < 1e-3
    assert [f.movement for f in doc.frames[:4]] == [[], ["pan"], ["pan"], ["pan"]]
    w0 = doc.frames[0]
    assert w0.camera_height == pytest.approx(1.5, abs=0.03)  # the floor from the people's feet (at z = 0; their foot joints 2-4 cm above)
    assert doc.floor_source == "people_feet"
    distance = np.linalg.norm(target.pelvis - np.array([0.0, -5.0, 1.5]))
    assert {p.track_id: p.distance for p in w0.people}[1] == pytest.approx(distance, rel=1e-3)
    assert w0.shot_scale in ("LS", "MLS") and doc.frames[-1].shot_scale in ("CU", "MCU", "ECU")
    rows = {(r.shot, r.track_id, r.target_track_id): r for r in doc.looks_at}
    assert rows[("wide", 0, 1)].frames == 4 and rows[("wide", 0, 1)].seconds == pytest.approx(2.0)
    assert {t.track_id: t.frames for t in doc.episode.screen_time} == {0: 4, 1: 6}
    assert sum(doc.episode.fov_histogram.counts) == 6
    assert len(doc.plots) == 5
    for key in doc.plots:
        assert run.store.get_bytes(key)[:8] == b"\x89PNG\r\n\x1a\n"


def test_without_humans_it_says_what_is_missing(tmp_path, episode):
    spec = stage_spec(Stage.ANALYTICS)
    with pytest.raises(MissingArtifact, match="humans"):
        analytics_stage.main(spec.make_config(), run_in(tmp_path, None, episode[1]))


def test_a_humans_file_for_other_frames_is_refused(tmp_path, episode):
    humans, cameras, _, _ = episode
    other = cameras.model_copy(update={"frames": cameras.frames[1:]})
    with pytest.raises(InputError, match="w0"):
        analytics_stage.main(stage_spec(Stage.ANALYTICS).make_config(), run_in(tmp_path, humans, other))


def test_unknown_options_are_refused():
    with pytest.raises(ValueError, match="extra"):
        stage_spec(Stage.ANALYTICS).make_config({"gaze": {"head_tolerence_deg": 5}})
    with pytest.raises(ValueError, match="increase"):
        stage_spec(Stage.ANALYTICS).make_config({"shot_scale": {"cu": 0.5}})


def test_the_command_line_runs_it_over_a_finished_humans_stage(tmp_path, episode):  # bad options: tests/cli
    from tests.cli.test_cli import run_cli

    humans, cameras, _, _ = episode
    out = tmp_path / "out"
    run_in(out, humans, cameras)  # OUT holds the humans stage's output: only analytics runs
    (tmp_path / "ep").mkdir()
    r = run_cli("run", str(tmp_path / "ep"), "--out", str(out / "store"), "--stages", "analytics", "--quiet")
    assert r.returncode == 0, r.stderr
    doc = AnalyticsFile.model_validate_json((out / "store" / keys.ANALYTICS).read_text())
    assert [s.shot for s in doc.shots] == ["wide", "reverse"]


def test_frames_without_people_still_get_camera_figures(tmp_path, episode, body):
    humans, cameras, _, _ = episode
    empty = humans.model_copy(update={"frames": [f.model_copy(update={"people": []}) for f in humans.frames]})
    run = run_in(tmp_path, empty, cameras)
    summary = analytics_stage.main(stage_spec(Stage.ANALYTICS).make_config({"plots": False}), run, body=body)
    doc = run.store.get_model(keys.ANALYTICS, AnalyticsFile)
    assert summary.gazes == 0 and doc.looks_at == [] and doc.floor_height is None
    assert [f.camera_height for f in doc.frames] == [None] * 6 and all(f.fov_h_deg > 0 for f in doc.frames)


def test_the_stage_reads_the_humans_stages_face_scores(tmp_path, episode, body):
    """Fits whose face score says no face was found around the head: every head is judged to face away from the
    camera, where without scores (a humans.json older than them) the keypoints (the front of the face seen) turn
    the faces towards it. No frame is in the store: the stage decodes none."""
    humans, cameras, _, _ = episode
    no_face = humans.model_copy(update={"frames": [
        f.model_copy(update={"people": [p.model_copy(update={"face_score": 0.05}) for p in f.people]})
        for f in humans.frames]})
    run = run_in(tmp_path / "scored", no_face, cameras)
    analytics_stage.main(analytics_stage.AnalyticsConfig(), run, body=body)
    gaze = run.store.get_model(keys.ANALYTICS_GAZE, GazeFile)
    assert all(not p.face_towards_camera for f in gaze.frames for p in f.people)
    bare = run_in(tmp_path / "bare", humans, cameras)
    analytics_stage.main(analytics_stage.AnalyticsConfig(), bare, body=body)
    seen = bare.store.get_model(keys.ANALYTICS_GAZE, GazeFile)
    assert any(p.face_towards_camera for f in seen.frames for p in f.people)
