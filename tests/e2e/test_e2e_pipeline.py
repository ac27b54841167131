"""End to end through every stage queue, as a media platform would use the service: a real API process, one
Celery worker consuming every stage's queue, the real Redis, a local store. A tiny generated sitcom episode (posed
anny actors, recurring cameras, shot changes; its truth kept aside) is POSTed over HTTP with the product's defaults
(its own person detector and keypoints, its own SfM) and polled until the pipeline finishes; the artifacts are then
fetched through the API alone and scored against the truth with the scorer `sitcoms3d demo` uses on its embedded
run, so the HTTP path is shown to give what the demo gives."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from evaluation.episode import score_episode
from shared.contracts.analytics import AnalyticsFile, FrameGaze
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile, PeopleFile
from shared.contracts.jobs import STAGE_ORDER, Stage
from shared.geometry.density_grid import DensityGrid
from shared.synthetic.sitcom import generate_sitcom_episode, sitcom_config
from tests.cli.test_demo import TINY
from tests.e2e.test_e2e_workers import Stack

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def stack(tmp_path_factory, redis_client):
    s = Stack(tmp_path_factory.mktemp("e2e_pipeline"))
    try:
        s.start_api()
        s.start_worker(queues=tuple(stage.value for stage in Stage))  # a stage added later is consumed too
        yield s
    finally:
        s.stop()


@pytest.mark.timeout(1200)  # a few minutes on a quiet 2-core machine; allow for a loaded one
def test_a_generated_episode_runs_every_stage_through_its_queue_and_scores_as_the_demo(stack: Stack, tmp_path):
    pytest.importorskip("anny")
    episode = generate_sitcom_episode(tmp_path / "generated", TINY.episode.model_copy(update={"seed": 2}))
    folder = stack.episodes / "sitcom"
    shutil.copytree(episode.episode_dir, folder)
    stages = [s.value for s in STAGE_ORDER]
    r = stack.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}, "stages": stages,
                                         "options": TINY.options})
    assert r.status_code == 202, r.text
    ids = r.json()
    assert set(ids["stage_job_ids"]) == set(stages)
    job = stack.wait_job(ids["pipeline_job_id"], {"succeeded", "failed", "cancelled"}, timeout=1000)
    assert job["state"] == "succeeded", job
    for stage in stages:
        stage_job = stack.get(f"/v1/jobs/{ids['stage_job_ids'][stage]}").json()
        assert stage_job["state"] == "succeeded" and stage_job["progress"] == 1.0, (stage, stage_job)
        assert stage_job["attempts"] == 1, (stage, stage_job)
    # each stage ran on the worker that consumes its own queue (the worker logs the task names it receives)
    log = (stack.root / "worker.log").read_text(errors="replace")
    for stage in stages:
        assert f"sitcoms3d.stage.{stage}[{ids['stage_job_ids'][stage]}] succeeded" in log, stage

    # every artifact of the pipeline, fetched over HTTP into a folder laid out as the embedded runner's output
    result = tmp_path / "fetched"
    listed = stack.get(f"/v1/jobs/{ids['pipeline_job_id']}/artifacts").json()
    for artifact in listed:
        got = stack.get(artifact["url"])
        assert got.status_code == 200 and len(got.content) == artifact["size"], artifact["key"]
        target = result / artifact["key"]
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(got.content)
    keys = {a["key"] for a in listed}
    assert {"frames.json", "cameras.json", "nerf/density_grid.npz", "nerf/training.json", "humans/humans.json",
            "humans/people.json", "humans/reid.json", "analytics/analytics.json", "analytics/gaze.json"} <= keys, sorted(keys)

    cams = CamerasFile.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/cameras").json())
    assert cams == CamerasFile.model_validate_json((result / "cameras.json").read_bytes())
    grid = DensityGrid.load(result / "nerf" / "density_grid.npz")
    assert grid.sigma.shape == (32, 32, 32) and np.isfinite(grid.sigma).all() and grid.sigma.max() > 0
    assert json.loads((result / "nerf" / "training.json").read_text())["steps"] == 60
    humans = HumansFile.model_validate_json((result / "humans" / "humans.json").read_bytes())
    people = PeopleFile.model_validate_json((result / "humans" / "people.json").read_bytes())
    # 60 steps leave fog: the grid carries the nerf stage's verdict, and the humans stage follows it
    assert grid.quality is not None and humans.structure_term == grid.quality.trusted
    assert {p.track_id for f in humans.frames for p in f.people} == {p.track_id for p in people.people}
    served = PeopleFile.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/people").json())
    assert served == people
    # the analytics stage ran on the same humans: one figure row per frame, a gaze per fitted person
    analytics = AnalyticsFile.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/analytics").json())
    assert [f.image_name for f in analytics.frames] == [f.image_name for f in humans.frames]
    busy = max(humans.frames, key=lambda f: len(f.people))
    gaze = FrameGaze.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/frames/{busy.image_name}/gaze").json())
    assert [g.track_id for g in gaze.people] == [p.track_id for p in busy.people]

    # scored against the truth exactly as the demo scores its embedded run (tests/cli/test_demo.py)
    score = score_episode(result, episode.truth, episode.truth_path.parent)
    assert score.cameras.registered == score.cameras.frames and score.cameras.median_rotation_deg < 1.0
    assert score.set_grid is not None and score.set_grid.median_relative_depth_error is not None
    d = score.detections
    assert d is not None and d.true_people > 0 and d.detected >= 0.6 * d.true_people, d
    assert score.people and score.people[0].matched > 0
    assert score.reid is not None and score.reid.shot_changes == len(episode.truth.shot_changes)
