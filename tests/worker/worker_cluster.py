"""Real Celery worker processes against a private redis-server, for crash tests and the soak (bench/ops/soak.py).

Each worker runs in its own session, so `kill()` SIGKILLs it with its pool children and their COLMAP processes at
once, as when a host or a container dies. Jobs are submitted straight to the repository and the queue (no API).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.api.services.episodes import new_episode_records
from services.pipeline.options import parse_options
from services.pipeline.registry import plan_stages
from shared.config import Settings
from shared.contracts.jobs import EpisodeRecord, EpisodeSource, JobRecord, Stage
from shared.jobs.queue import enqueue, make_celery
from shared.jobs.repository import JobRepository
from shared.store.local import LocalStore
from shared.synthetic import SyntheticEpisodeConfig
from tests.conftest import REPO_ROOT
from tests.worker.redis_server import RedisServer

TERMINAL = {"succeeded", "failed", "cancelled"}
TENANT = "soak"
SMALL_EPISODE = SyntheticEpisodeConfig(seed=3, width=320, height=240, n_shots=4, frames_per_shot=3, write_depth=False)
FAST_SFM = {"sfm": {"max_num_features": 2048}}


class Worker:
    def __init__(self, proc: subprocess.Popen, log: Path) -> None:
        self.proc, self.log = proc, log

    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """SIGKILL the worker's whole session: its main process, pool children and their subprocesses."""
        if self.alive():
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=30)

    def stop(self) -> None:
        if not self.alive():
            return
        os.killpg(self.proc.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.kill()

    def text(self) -> str:
        return self.log.read_text(errors="replace")

    def pids(self) -> set[int]:
        """The processes of the worker's session (a pool child runs the task)."""
        out = set()
        for proc in Path("/proc").iterdir():
            if proc.name.isdigit():
                try:
                    if os.getsid(int(proc.name)) == self.proc.pid:
                        out.add(int(proc.name))
                except OSError:
                    continue
        return out


class Cluster:
    """A store, an episodes folder, a private Redis and the workers started against them."""

    def __init__(self, root: Path, lease_ttl_s: int = 6, visibility_timeout_s: int = 8, reap_interval_s: float = 2.0,
                 max_job_attempts: int = 3, extra_env: dict[str, str] | None = None) -> None:
        self.root = root
        # episode folders of the TENANT, in its own folder under the allowed root
        self.episodes, self.store_root, self.work = root / "episodes" / TENANT, root / "store", root / "work"
        for d in (self.episodes, self.store_root, self.work):
            d.mkdir(parents=True, exist_ok=True)
        self.redis = RedisServer(root)
        self.settings = Settings(redis_url=self.redis.url, store_root=self.store_root,
                                 allowed_roots=[root / "episodes"], work_dir=self.work, lease_ttl_s=lease_ttl_s,
                                 visibility_timeout_s=visibility_timeout_s,
                                 unacked_restore_interval_s=1, reap_interval_s=reap_interval_s,
                                 max_job_attempts=max_job_attempts, redis_retry_s=60)
        self.env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "SITCOMS3D_REDIS_URL": self.redis.url,
                    "SITCOMS3D_STORE_ROOT": str(self.store_root),
                    "SITCOMS3D_ALLOWED_ROOTS": json.dumps([str(root / "episodes")]),
                    "SITCOMS3D_WORK_DIR": str(self.work), "SITCOMS3D_LEASE_TTL_S": str(lease_ttl_s),
                    "SITCOMS3D_VISIBILITY_TIMEOUT_S": str(visibility_timeout_s),
                    "SITCOMS3D_UNACKED_RESTORE_INTERVAL_S": "1", "SITCOMS3D_REAP_INTERVAL_S": str(reap_interval_s),
                    "SITCOMS3D_MAX_JOB_ATTEMPTS": str(max_job_attempts), "SITCOMS3D_REDIS_RETRY_S": "60",
                    "OMP_NUM_THREADS": "1", **(extra_env or {})}
        self.workers: list[Worker] = []
        self._celery = None
        self._repo: JobRepository | None = None

    def __enter__(self) -> "Cluster":
        self.redis.start()
        return self

    def __exit__(self, *exc) -> None:
        for w in self.workers:
            w.stop()
        self.redis.stop(signal.SIGTERM)

    @property
    def repo(self) -> JobRepository:
        if self._repo is None:
            self._repo = JobRepository.from_url(self.redis.url, retry_s=60)
        return self._repo

    @property
    def store(self) -> LocalStore:
        return LocalStore(self.store_root)

    def start_worker(self, queues: str = ",".join(s.value for s in Stage), wait_ready: bool = True) -> Worker:
        n = len(self.workers)
        log = self.root / f"worker{n}.log"
        proc = subprocess.Popen(
            [sys.executable, "-m", "celery", "-A", "services.worker.celery_worker", "worker", "-Q", queues,
             "--concurrency", "1", "--loglevel", "INFO", "-n", f"w{n}-{self.redis.port}@%h", "--without-gossip",
             "--without-mingle", "--without-heartbeat"],
            cwd=REPO_ROOT, env=self.env, stdout=open(log, "ab"), stderr=subprocess.STDOUT, start_new_session=True)
        worker = Worker(proc, log)
        self.workers.append(worker)
        if wait_ready:
            deadline = time.time() + 120
            while "ready." not in worker.text():
                if not worker.alive() or time.time() > deadline:
                    raise RuntimeError(f"worker did not start:\n{worker.text()[-3000:]}")
                time.sleep(0.3)
        return worker

    def submit(self, folder: Path, stages: list[Stage], options: dict | None = None, tenant: str = TENANT
               ) -> tuple[EpisodeRecord, list[JobRecord]]:
        """Records and the first task of an episode running `stages` and those they require (ingest first), as the
        API would; jobs are [pipeline, *stage jobs in order]."""
        episode, jobs = new_episode_records(tenant, EpisodeSource(kind="folder", location=str(folder)),
                                            plan_stages(stages), parse_options(options or {}))
        self.repo.create_episode(episode, jobs)
        if self._celery is None:
            self._celery = make_celery(self.settings)
        enqueue(self._celery, jobs[1])
        return episode, jobs

    def wait(self, job_id: str, states: set[str], timeout: float) -> JobRecord:
        deadline = time.time() + timeout
        while True:
            job = self.repo.get_job(job_id)
            if job.state.value in states:
                return job
            if time.time() > deadline:
                logs = "\n".join(w.text()[-2500:] for w in self.workers)
                raise AssertionError(f"job {job_id} still {job.state.value} ({job.message}) after {timeout} s:\n{logs}")
            time.sleep(0.2)

    def wait_running(self, job_id: str, timeout: float, min_progress: float = 0.0) -> JobRecord:
        """Until the job runs (and has reported at least `min_progress`)."""
        deadline = time.time() + timeout
        while True:
            job = self.repo.get_job(job_id)
            if job.state.value == "running" and job.progress >= min_progress:
                return job
            if job.state.terminal or time.time() > deadline:
                raise AssertionError(f"job {job_id} is {job.state.value} ({job.message}), not running")
            time.sleep(0.1)

    def holder_of(self, job_id: str) -> Worker | None:
        """The worker whose process holds the job's lease (owner ids are host:pid:nonce)."""
        holder = self.repo.lease_holder(job_id)
        if holder is None:
            return None
        pid = int(holder.split(":")[1])
        return next((w for w in self.workers if pid in w.pids()), None)

    def leftovers(self, episode: EpisodeRecord) -> dict[str, list[str]]:
        """Store keys of the episode that no job lists as an artifact (partial or duplicated outputs), and
        artifacts that are not in the store."""
        jobs = [self.repo.get_job(j) for j in episode.stage_job_ids.values()]
        listed = {a for j in jobs for a in j.artifacts}
        stored = {i.key[len(episode.artifact_prefix()) + 1:] for i in self.store.list(episode.artifact_prefix())}
        return {"unlisted": sorted(stored - listed), "missing": sorted(listed - stored)}
