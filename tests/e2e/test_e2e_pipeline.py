"""End to end through every stage queue: a real API process, one Celery worker consuming every stage's queue,
the real Redis (db 15), a local store. A generated episode (people given as OpenPose files made from anny bodies
standing where the episode's people stand) is POSTed over HTTP and polled until the pipeline finishes; then what
a user would check is checked through the API alone."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from services.humans import skeleton
from evaluation.humans.synthetic import random_bodies
from shared.contracts.analytics import AnalyticsFile, FrameGaze
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile, PeopleFile
from shared.contracts.jobs import STAGE_ORDER, Stage
from shared.geometry.density_grid import DensityGrid
from tests.e2e.test_e2e_workers import Stack

pytestmark = pytest.mark.slow

# Steps, not seconds, bound the NeRF: a loaded machine must not change what is tested.
FAST = {
    "sfm": {"max_num_features": 4096},
    "nerf": {"data": {"downscale": 8}, "grid_resolution": 32, "heldout_renders": 1, "mesh": False, "video": False,
             "views": {"max_views": 10}, "checkpoint_sync_s": 0,
             "trainer": {"max_steps": 60, "time_budget_s": 600, "checkpoint_interval": 30, "eval_interval": 30,
                         "eval_rays": 1024,
                         "model": {"field": {"hash_grid": {"num_levels": 8, "log2_table_size": 14, "base_resolution": 8,
                                                           "max_resolution": 128},
                                             "density_hidden": 32, "color_hidden": 32, "appearance_dim": 4},
                                   "occupancy": {"resolution": 32, "warmup_steps": 32, "update_every": 8},
                                   "steps_per_diagonal": 128}}},
    "humans": {"keypoints": "openpose"},
}


def write_openpose(episode, folder: Path) -> dict[str, list[int]]:
    """OpenPose BODY_25 files for every frame: an anny body at each person's place, projected with the frame's
    true camera. Returns the person ids written per frame, in detection order."""
    pytest.importorskip("anny")
    from services.humans.body.anny import AnnyBody

    body = AnnyBody()
    people = sorted({p.person_id for f in episode.occluders for p in f.people})
    bodies = random_bodies(body, len(people), seed=5)
    cams = {f.image_name: f for f in episode.cameras.frames}
    written: dict[str, list[int]] = {}
    for frame in episode.occluders:
        cam = cams[frame.image_name]
        w2c = np.linalg.inv(np.asarray(cam.camtoworld))
        out, written[frame.image_name] = [], []
        for pose in frame.people:
            params = bodies.detach()
            k = people.index(pose.person_id)
            params.transl = params.transl.clone()
            params.transl[k, :2] = torch.tensor([pose.x, pose.y])
            params.orient = params.orient.clone()
            params.orient[k] = torch.tensor([0.0, 0.0, pose.yaw])
            joints = body(params).joints.double().numpy()[k]
            # standing on the room's floor, as people do (the monocular fit uses the floor as ground contact)
            joints[:, 2] += episode.scene.room.lo()[2] - joints[:, 2].min()
            in_cam = joints @ w2c[:3, :3].T + w2c[:3, 3]
            uv = in_cam @ np.asarray(cam.intrinsics).T
            xy = uv[:, :2] / uv[:, 2:3]
            seen = (in_cam[:, 2] > 0.1) & (xy[:, 0] >= 0) & (xy[:, 0] < cam.width) & (xy[:, 1] >= 0) & (
                xy[:, 1] < cam.height)
            if seen.sum() < 12:
                continue
            b_xy, b_c = skeleton.to_body25(np.where(seen[:, None], xy, 0.0), seen.astype(float))
            out.append({"pose_keypoints_2d": np.concatenate([b_xy, b_c[:, None]], 1).reshape(-1).tolist()})
            written[frame.image_name].append(pose.person_id)
        path = folder / "openpose" / f"{Path(frame.image_name).with_suffix('')}_keypoints.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"version": 1.3, "people": out}))
    return written


@pytest.fixture(scope="module")
def stack(tmp_path_factory, redis_client):
    s = Stack(tmp_path_factory.mktemp("e2e_pipeline"))
    try:
        s.start_api()
        s.start_worker(queues=tuple(stage.value for stage in Stage))  # a stage added later is consumed too
        yield s
    finally:
        s.stop()


@pytest.mark.timeout(900)  # ~4 min on a quiet 2-core machine; allow for a loaded one
def test_every_stage_runs_through_its_queue(stack: Stack, synthetic_episode):
    folder = stack.episodes / "pipeline"
    shutil.copytree(synthetic_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
    written = write_openpose(synthetic_episode, folder)
    detections = sum(len(ids) for ids in written.values())
    assert detections >= 10
    stages = [s.value for s in STAGE_ORDER]
    r = stack.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}, "stages": stages,
                                         "options": FAST})
    assert r.status_code == 202, r.text
    ids = r.json()
    assert set(ids["stage_job_ids"]) == set(stages)
    job = stack.wait_job(ids["pipeline_job_id"], {"succeeded", "failed", "cancelled"}, timeout=600)
    assert job["state"] == "succeeded", job
    jobs = {s: stack.get(f"/v1/jobs/{ids['stage_job_ids'][s]}").json() for s in stages}
    for stage, stage_job in jobs.items():
        assert stage_job["state"] == "succeeded" and stage_job["progress"] == 1.0, (stage, stage_job)
        assert stage_job["attempts"] == 1, (stage, stage_job)
    # each stage ran on the worker that consumes its own queue (the worker logs the task names it receives)
    log = (stack.root / "worker.log").read_text(errors="replace")
    for stage in stages:
        assert f"sitcoms3d.stage.{stage}[{ids['stage_job_ids'][stage]}] succeeded" in log, stage

    cams = CamerasFile.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/cameras").json())
    assert sum(f.registered for f in cams.frames) >= len(cams.frames) - 1 >= 16

    def artifact(stage: str, key: str) -> bytes:
        listed = {a["key"]: a for a in stack.get(f"/v1/jobs/{ids['stage_job_ids'][stage]}/artifacts").json()}
        assert key in listed, (stage, key, sorted(listed))
        r = stack.get(listed[key]["url"])
        assert r.status_code == 200 and len(r.content) == listed[key]["size"]
        return r.content

    grid_file = stack.root / "density_grid.npz"
    grid_file.write_bytes(artifact("nerf", "nerf/density_grid.npz"))
    grid = DensityGrid.load(grid_file)
    assert grid.sigma.shape == (32, 32, 32) and np.isfinite(grid.sigma).all() and grid.sigma.max() > 0
    training = json.loads(artifact("nerf", "nerf/training.json"))
    assert training["steps"] == 60

    humans = HumansFile.model_validate_json(artifact("humans", "humans/humans.json"))
    people = PeopleFile.model_validate_json(artifact("humans", "humans/people.json"))
    # 60 steps leave fog: the grid carries the nerf stage's verdict, and the humans stage follows it
    assert grid.quality is not None
    assert humans.structure_term == grid.quality.trusted, (grid.quality, humans.structure_term)
    fitted = {f.image_name: f.people for f in humans.frames}
    assert all(len(fitted.get(name, [])) <= len(ids) for name, ids in written.items())  # nobody made up
    found = sum(len(p) for p in fitted.values())
    assert found >= 0.8 * detections, (found, detections)
    # the keypoints are exact projections of anny bodies: the fitted bodies reproject onto them
    errors = [p.reprojection_error_px for ps in fitted.values() for p in ps]
    assert float(np.median(errors)) < 8.0, sorted(errors)
    # at most one track per person and shot (matching people across these shot changes is not checked here)
    shots = {f.image_name: f.shot for f in synthetic_episode.occluders}
    assert 1 <= len(people.people) <= len({(shots[n], i) for n, ids in written.items() for i in ids})
    assert {p.track_id for ps in fitted.values() for p in ps} == {p.track_id for p in people.people}
    served = PeopleFile.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/people").json())
    assert [p.track_id for p in served.people] == [p.track_id for p in people.people]
    # the analytics stage ran on the same humans: one figure row per frame, a gaze per fitted person
    analytics = AnalyticsFile.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/analytics").json())
    assert [f.image_name for f in analytics.frames] == [f.image_name for f in humans.frames]
    busy = max(humans.frames, key=lambda f: len(f.people))
    gaze = FrameGaze.model_validate(stack.get(f"/v1/episodes/{ids['episode_id']}/frames/{busy.image_name}/gaze").json())
    assert [g.track_id for g in gaze.people] == [p.track_id for p in busy.people]
