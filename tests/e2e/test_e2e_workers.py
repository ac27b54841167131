"""End to end: a real API server process, real Celery worker processes, the real Redis (db 15), a local store."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import pytest
import redis

from services.worker.runner import run_job
from shared.config import Settings
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import JobState
from shared.jobs.repository import JobRepository
from shared.store.local import LocalStore
from tests.conftest import REPO_ROOT, TEST_REDIS_URL, free_port, shared_data

pytestmark = pytest.mark.slow

HEADERS = {"X-API-Key": "e2e-key"}
FAST_SFM = {"preset": "quick"}


class Stack:
    def __init__(self, root: Path) -> None:
        self.root = root
        self.episodes = root / "episodes" / "e2e"  # the tenant's own folder under the allowed root
        self.store_root = root / "store"
        self.episodes.mkdir(parents=True, exist_ok=True)
        self.env = {**os.environ, "SITCOMS3D_REDIS_URL": TEST_REDIS_URL, "SITCOMS3D_STORE_ROOT": str(self.store_root),
                    "SITCOMS3D_ALLOWED_ROOTS": json.dumps([str(root / "episodes")]),
                    "SITCOMS3D_API_KEYS": "e2e-key:e2e", "SITCOMS3D_WORK_DIR": str(root / "work")}
        (root / "work").mkdir(exist_ok=True)
        self.port = free_port()
        self.api: subprocess.Popen | None = None
        self.worker: subprocess.Popen | None = None

    def start_api(self) -> None:
        log = open(self.root / "api.log", "ab")
        self.api = subprocess.Popen([sys.executable, "-m", "services.cli.main", "serve", "--port", str(self.port)],
                                    cwd=REPO_ROOT, env=self.env, stdout=log, stderr=log)
        deadline = time.time() + 60
        while time.time() < deadline:
            try:
                if httpx.get(self.url("/healthz"), timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.3)
        raise RuntimeError((self.root / "api.log").read_text()[-3000:])

    def start_worker(self, queues: tuple[str, ...] = ("ingest", "sfm")) -> None:
        log = open(self.root / "worker.log", "ab")
        self.worker = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "services.worker.celery_worker", "worker", "-Q", ",".join(queues),
             "--concurrency", "1", "--loglevel", "INFO", "-n", f"e2e-{self.port}@%h", "--without-gossip",
             "--without-mingle", "--without-heartbeat"],
            cwd=REPO_ROOT, env=self.env, stdout=log, stderr=log)
        deadline = time.time() + 90
        while time.time() < deadline:
            if "ready." in (self.root / "worker.log").read_text(errors="replace"):
                return
            time.sleep(0.5)
        raise RuntimeError((self.root / "worker.log").read_text()[-3000:])

    @staticmethod
    def _stop(proc: subprocess.Popen | None) -> None:
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def stop_api(self) -> None:
        self._stop(self.api)

    def stop(self) -> None:
        self.stop_api()
        self._stop(self.worker)

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"

    def get(self, path: str, **kw) -> httpx.Response:
        return httpx.get(self.url(path), headers=HEADERS, timeout=30, **kw)

    def post(self, path: str, **kw) -> httpx.Response:
        return httpx.post(self.url(path), headers=HEADERS, timeout=120, **kw)

    def wait_job(self, job_id: str, states: set[str], timeout: float = 420) -> dict:
        deadline = time.time() + timeout
        while time.time() < deadline:
            r = self.get(f"/v1/jobs/{job_id}")
            assert r.status_code == 200, f"job {job_id}: {r.status_code} {r.text[:300]} (Redis db flushed by another run?)"
            job = r.json()
            if job["state"] in states:
                return job
            time.sleep(0.5)
        raise AssertionError(f"job {job_id} still {job} after {timeout} s; worker log:\n"
                             + (self.root / "worker.log").read_text(errors="replace")[-3000:])


@pytest.fixture(scope="module")
def stack(tmp_path_factory, redis_client):
    s = Stack(tmp_path_factory.mktemp("e2e"))
    try:
        s.start_api()
        s.start_worker()
        yield s
    finally:
        s.stop()


def colmap_children(root: Path) -> list[str]:
    """The command lines of the isolated COLMAP processes working under `root` (this stack's work dir), not
    those of another test run on the same machine."""
    out = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if "services.sfm.isolated" in cmd and str(root) in cmd:
                out.append(cmd)
    return out


def test_synthetic_folder_end_to_end(stack: Stack, synthetic_episode):
    folder = stack.episodes / "synthetic"
    shutil.copytree(synthetic_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
    r = stack.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}, "options": FAST_SFM})
    assert r.status_code == 202, r.text
    ids = r.json()
    job = stack.wait_job(ids["pipeline_job_id"], {"succeeded", "failed", "cancelled"})
    assert job["state"] == "succeeded", job
    sfm = stack.get(f"/v1/jobs/{ids['stage_job_ids']['sfm']}").json()
    assert sfm["progress"] == 1.0 and sfm["attempts"] == 1
    cams = stack.get(f"/v1/episodes/{ids['episode_id']}/cameras").json()
    assert cams["schema"] == "sitcoms3d.cameras/v1"
    registered = [f for f in cams["frames"] if f["registered"]]
    assert len(registered) >= len(cams["frames"]) - 1 >= 16
    # the pipeline's artifacts: frames.json and masks/ come from the ingest stage, the rest from sfm
    listed = {a["key"]: a for a in stack.get(f"/v1/jobs/{ids['pipeline_job_id']}/artifacts").json()}
    assert {"cameras.json", "frames.json", "sfm/points3d.ply", "exports/nerfstudio/transforms.json",
            "exports/sitcoms3d/cameras.json"} <= set(listed)
    assert any(k.startswith("masks/") for k in listed) and any(k.startswith("sfm/model/text/") for k in listed)
    body = stack.get(listed["cameras.json"]["url"]).content
    assert json.loads(body) == cams

    # the records outlive the API process
    stack.stop_api()
    stack.start_api()
    again = stack.get(f"/v1/jobs/{ids['pipeline_job_id']}").json()
    assert again["state"] == "succeeded" and again["artifacts"] == job["artifacts"]


def test_fox_subset_uploaded_end_to_end(stack: Stack, tmp_path):
    fox = shared_data("fox", "data", "nerf", "fox", "images")
    files = []
    for src in sorted(fox.glob("*.jpg"))[:12]:
        img = cv2.resize(cv2.imread(str(src)), (270, 480), interpolation=cv2.INTER_AREA)
        files.append(("files", (f"images/{src.name}", cv2.imencode(".jpg", img)[1].tobytes(), "image/jpeg")))
    r = stack.post("/v1/episodes", files=files, data={"stages": "sfm", "options": json.dumps(FAST_SFM)})
    assert r.status_code == 202, r.text
    ids = r.json()
    job = stack.wait_job(ids["stage_job_ids"]["sfm"], {"succeeded", "failed", "cancelled"})
    assert job["state"] == "succeeded", job
    cams = stack.get(f"/v1/episodes/{ids['episode_id']}/cameras").json()
    assert sum(f["registered"] for f in cams["frames"]) >= 11
    # a real phone camera: focal near 1375.5 scaled to 270 px wide (~344 px)
    focals = [f["intrinsics"][0][0] for f in cams["frames"] if f["registered"]]
    assert all(abs(f / (1375.5 * 0.25) - 1) < 0.1 for f in focals), focals


def test_cancel_stops_the_running_reconstruction(stack: Stack, synthetic_episode):
    folder = stack.episodes / "to_cancel"
    shutil.copytree(synthetic_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
    slow = {"sfm": {"max_num_features": 16000, "max_image_size": 3200}}
    ids = stack.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}, "options": slow}).json()
    sfm_id = ids["stage_job_ids"]["sfm"]
    deadline = time.time() + 120
    while not colmap_children(stack.root):
        assert time.time() < deadline, "the reconstruction never started"
        assert stack.get(f"/v1/jobs/{sfm_id}").json()["state"] in ("queued", "running")
        time.sleep(0.2)
    r = stack.post(f"/v1/jobs/{ids['pipeline_job_id']}/cancel")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    deadline = time.time() + 15
    while colmap_children(stack.root):
        assert time.time() < deadline, "the COLMAP process still runs after cancel"
        time.sleep(0.2)
    time.sleep(1.0)
    sfm = stack.get(f"/v1/jobs/{sfm_id}").json()
    assert sfm["state"] == "cancelled"
    assert stack.get(f"/v1/episodes/{ids['episode_id']}/cameras").status_code == 409
    store = LocalStore(stack.store_root)
    assert not store.exists(f"tenants/e2e/episodes/{ids['episode_id']}/cameras.json")


def test_redelivered_task_of_a_finished_job_does_nothing(stack: Stack, synthetic_episode):
    # a job of its own, finished by the worker (known cameras: no reconstruction), then its task handed out again
    folder = stack.episodes / "redelivered"
    shutil.copytree(synthetic_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
    cameras = json.loads(synthetic_episode.cameras.to_json())
    r = stack.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}, "cameras": cameras})
    assert r.status_code == 202, r.text
    sfm_id = r.json()["stage_job_ids"]["sfm"]
    assert stack.wait_job(sfm_id, {"succeeded", "failed", "cancelled"})["state"] == "succeeded"
    repo = JobRepository(redis.Redis.from_url(TEST_REDIS_URL))
    done = repo.get_job(sfm_id)
    store = LocalStore(stack.store_root)
    cameras_key = f"tenants/e2e/episodes/{done.episode_id}/cameras.json"
    version = store.version(cameras_key)
    calls = []
    state = run_job(done.id, Settings(redis_url=TEST_REDIS_URL, store_root=stack.store_root), repo, store,
                    calls.append)
    assert state == JobState.SUCCEEDED and calls == []  # nothing enqueued again
    after = repo.get_job(done.id)
    assert after.attempts == done.attempts == 1 and after.updated_at == done.updated_at
    assert store.version(cameras_key) == version  # nothing rewritten


def test_cli_submit_uploads_waits_with_progress_and_downloads(stack: Stack, synthetic_episode, tmp_path):
    folder = tmp_path / "upload"
    shutil.copytree(synthetic_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
    out = tmp_path / "downloaded"
    # known cameras (the SfM stage aligns them instead of reconstructing): the client is under test, not SfM
    known = tmp_path / "cameras.json"
    known.write_text(synthetic_episode.cameras.to_json())
    done = subprocess.run(
        [sys.executable, "-m", "services.cli.main", "submit", str(folder), "--server", stack.url(""), "--stages", "sfm",
         "--cameras", str(known), "--options", json.dumps(FAST_SFM), "--wait", "--poll-s", "0.5", "--timeout-s", "400",
         "--download", str(out)],
        cwd=REPO_ROOT, env={**stack.env, "SITCOMS3D_API_KEY": HEADERS["X-API-Key"]}, capture_output=True, text=True,
        timeout=460)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "pipeline succeeded" in done.stdout
    # progress while it runs: a stage seen running (with known cameras sfm may finish between two 0.5 s polls)
    assert any(line.split()[1:2] == ["running"] for line in done.stdout.splitlines() if line.split()), done.stdout
    cams = CamerasFile.model_validate_json((out / "cameras.json").read_bytes())
    assert sum(f.registered for f in cams.frames) >= len(cams.frames) - 1 >= 16
    assert (out / "frames.json").is_file() and (out / "exports" / "nerfstudio" / "transforms.json").is_file()


def test_cli_submit_refuses_a_bad_option_before_uploading(stack: Stack, tmp_path):
    (tmp_path / "ep").mkdir()
    (tmp_path / "ep" / "a.jpg").write_bytes(b"x")
    done = subprocess.run([sys.executable, "-m", "services.cli.main", "submit", str(tmp_path / "ep"), "--server",
                           stack.url(""), "--api-key", "wrong", "--options", '{"sfm": {"max_image_sizee": 1}}'],
                          cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "options.sfm.max_image_sizee" in done.stderr
    done = subprocess.run([sys.executable, "-m", "services.cli.main", "submit", str(tmp_path / "ep"), "--server",
                           stack.url(""), "--api-key", "wrong"], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "unauthorized" in done.stderr


def test_a_generated_client_drives_submit_poll_fetch(stack: Stack, synthetic_episode, tmp_path):
    from tests.api.test_openapi_consumers import generate_client

    package, _ = generate_client(tmp_path)
    sys.path.insert(0, str(package.parent))
    try:
        from sitcoms3d_generated.api.episodes import create_episode_v1_episodes_post, get_cameras_v1_episodes_episode_id_cameras_get
        from sitcoms3d_generated.api.jobs import download_artifact_v1_jobs_job_id_artifacts_key_get, get_job_v1_jobs_job_id_get
        from sitcoms3d_generated.client import AuthenticatedClient
        from sitcoms3d_generated.models import EpisodeCreate, EpisodeCreated, JobOut

        folder = stack.episodes / "generated_client"
        shutil.copytree(synthetic_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
        client = AuthenticatedClient(base_url=stack.url(""), token=HEADERS["X-API-Key"], prefix="",
                                     auth_header_name="X-API-Key", timeout=httpx.Timeout(60))
        # known cameras (the SfM stage aligns them instead of reconstructing): the client is under test, not SfM
        cameras = json.loads(synthetic_episode.cameras.to_json())
        body = EpisodeCreate.from_dict({"source": {"kind": "folder", "path": str(folder)}, "stages": ["sfm"],
                                        "options": FAST_SFM, "cameras": cameras})
        created = create_episode_v1_episodes_post.sync(client=client, body=body)
        assert isinstance(created, EpisodeCreated), created
        deadline = time.time() + 400
        while True:
            job = get_job_v1_jobs_job_id_get.sync(job_id=created.pipeline_job_id, client=client)
            assert isinstance(job, JobOut) and time.time() < deadline, job
            if job.state.value in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.5)
        assert job.state.value == "succeeded", job.to_dict()
        cams = get_cameras_v1_episodes_episode_id_cameras_get.sync(episode_id=created.episode_id, client=client)
        assert cams.schema == "sitcoms3d.cameras/v1" and len(cams.frames) >= 16
        raw = download_artifact_v1_jobs_job_id_artifacts_key_get.sync_detailed(
            job_id=created.pipeline_job_id, key="cameras.json", client=client)
        assert raw.status_code == 200 and json.loads(raw.content)["frames"][0]["image_name"] == cams.frames[0].image_name
    finally:
        sys.path.remove(str(package.parent))
        for name in [m for m in sys.modules if m.startswith("sitcoms3d_generated")]:
            del sys.modules[name]
