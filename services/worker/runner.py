"""Runs one stage job from its record: the part of a worker that knows about jobs but not about Celery."""

from __future__ import annotations

import logging
import os
import socket
import tempfile
import uuid
from collections.abc import Callable
from pathlib import Path

import redis

from services.pipeline.options import parse_options
from services.pipeline.registry import reads_media, run_stage
from services.worker.context import LeaseHeartbeat, RedisStageContext
from services.worker.inputs import materialize_episode
from shared.config import Settings
from shared.contracts.jobs import JobError, JobRecord, JobState
from shared.errors import Cancelled, ErrorCode, Sitcoms3dError, TransientError
from shared.jobs.repository import JobRepository
from shared.logs import job_log_context
from shared.stage_contract import StageRun
from shared.store.base import ObjectStore, PrefixedStore

log = logging.getLogger(__name__)

TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (TransientError, redis.ConnectionError, redis.TimeoutError,
                                                      ConnectionError)

Enqueue = Callable[[JobRecord], None]


class LeaseHeld(Exception):
    """Another live worker holds the job's lease: the task is retried later, never dropped while the job may
    still need it (if that worker dies, its lease lapses and the retry takes the job over)."""

    def __init__(self, job_id: str, holder: str | None) -> None:
        super().__init__(f"job {job_id} is leased by {holder}")
        self.job_id, self.holder = job_id, holder


SCRATCH_PREFIX = "sitcoms3d-job-"
SCRATCH_OWNER_FILE = "LEASE_OWNER"


def job_scratch(settings: Settings, job_id: str, owner: str) -> tempfile.TemporaryDirectory:
    """The job's scratch folder, named by its job and holding its lease owner: if the worker is killed, the sweep
    (services/worker/sweep.py) removes it once that owner's lease has lapsed."""
    scratch = tempfile.TemporaryDirectory(prefix=f"{SCRATCH_PREFIX}{job_id}-", dir=settings.scratch_root())
    (Path(scratch.name) / SCRATCH_OWNER_FILE).write_text(owner)
    return scratch


def worker_identity() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def finish_pipeline(repo: JobRepository, parent_id: str, enqueue: Enqueue) -> None:
    """After a child ends: start the next stage, or settle the pipeline's own state."""
    parent = repo.get_job(parent_id)
    children = [repo.get_job(c) for c in parent.children]
    failed = next((c for c in children if c.state in (JobState.FAILED, JobState.CANCELLED)), None)
    if failed is not None:
        for c in children:
            if not c.state.terminal:
                repo.request_cancel(c.id)
                repo.finish(c.id, JobState.CANCELLED, f"skipped: stage {failed.stage.value} {failed.state.value}")
        repo.finish(parent_id, failed.state, f"stage {failed.stage.value} {failed.state.value}", error=failed.error)
        return
    current = next((c for c in children if not c.state.terminal), None)
    done = sum(c.state == JobState.SUCCEEDED for c in children)
    if current is None:
        artifacts = sorted({a for c in children for a in c.artifacts})
        repo.finish(parent_id, JobState.SUCCEEDED, "all stages succeeded", artifacts=artifacts)
        return
    repo.report_progress(parent_id, done / len(children), f"{done}/{len(children)} stages done")
    # Stages run in order: only the first unfinished one is started, and only if no worker has it yet. Sending
    # it again is safe: a second task with its id stands down on its lease, or on its terminal state.
    if current.state == JobState.QUEUED:
        repo.mark_dispatched(current.id)
        enqueue(current)


def _settle_after_redelivery(repo: JobRepository, job: JobRecord, enqueue: Enqueue) -> JobState:
    """A re-delivered task of a finished job: its worker may have died between `finish` and moving the pipeline
    on (enqueueing the next stage, settling the pipeline), so that is done again here."""
    log.info("job %s already %s: nothing to run (re-delivered task)", job.id, job.state.value)
    if job.parent_id and not repo.get_job(job.parent_id).state.terminal:
        finish_pipeline(repo, job.parent_id, enqueue)
    return job.state


def give_up(repo: JobRepository, job: JobRecord, enqueue: Enqueue, lease_owner: str | None = None) -> bool:
    """Fail a job that was started `attempts` times without finishing (each time its worker died), unless a worker
    other than `lease_owner` took its lease meanwhile. True if it was failed (and its pipeline moved on)."""
    failed = repo.give_up_unfinished(job.id, "no attempt finished", JobError(
        code=ErrorCode.ATTEMPTS_EXHAUSTED, message=f"started {job.attempts} times; each time its worker stopped "
                                                   "renewing the lease (killed, out of memory, lost its host)"),
        lease_owner=lease_owner)
    if failed is not None and failed.parent_id:
        finish_pipeline(repo, failed.parent_id, enqueue)
    return failed is not None


def run_job(job_id: str, settings: Settings, repo: JobRepository, store: ObjectStore, enqueue: Enqueue,
            renew_claim: Callable[[], None] | None = None) -> JobState:
    """Run a stage job to a terminal state. Re-raises transient errors so the task is retried with back-off, and
    LeaseHeld while another live worker runs it. A job whose worker died (its lease lapsed) is taken over.
    `renew_claim` extends the broker's claim on the task; it is called with each lease renewal."""
    job = repo.get_job(job_id)
    if job.state.terminal:
        return _settle_after_redelivery(repo, job, enqueue)
    if repo.cancel_requested(job_id):
        repo.finish(job_id, JobState.CANCELLED, "cancelled before it started")
        return JobState.CANCELLED
    owner = worker_identity()
    if not repo.acquire_lease(job_id, owner, settings.lease_ttl_s):
        raise LeaseHeld(job_id, repo.lease_holder(job_id))
    try:
        job = repo.get_job(job_id)  # as it is now that we hold the lease
        if job.state.terminal:
            return _settle_after_redelivery(repo, job, enqueue)
        if job.state == JobState.RUNNING:
            log.warning("job %s: taking over attempt %d from a worker that stopped renewing its lease",
                        job_id, job.attempts)
            repo.count_event("lease_takeover")
            if job.attempts >= settings.max_job_attempts:
                return JobState.FAILED if give_up(repo, job, enqueue, owner) else repo.get_job(job_id).state
        with job_log_context(job_id=job.id, tenant=job.tenant, stage=job.stage.value if job.stage else None,
                             episode_id=job.episode_id):
            return _run_leased(job, settings, repo, store, enqueue, owner, renew_claim)
    finally:
        repo.release_lease(job_id, owner)


def _run_leased(job: JobRecord, settings: Settings, repo: JobRepository, store: ObjectStore, enqueue: Enqueue,
                owner: str, renew_claim: Callable[[], None] | None) -> JobState:
    job = repo.mark_running(job.id, f"running on {owner} (attempt {job.attempts + 1})")
    if job.state.terminal:  # failed by the reaper or cancelled just before we took the lease: not ours to run
        log.info("job %s became %s before it started: standing down", job.id, job.state.value)
        return job.state
    if job.parent_id:
        repo.update_job(job.parent_id, lambda p: setattr(p, "state", JobState.RUNNING))
    episode = repo.get_episode(job.episode_id)
    episode_store = PrefixedStore(store, episode.artifact_prefix())
    heartbeat = LeaseHeartbeat(repo, job.id, owner, settings.lease_ttl_s, settings.heartbeat_interval_s(),
                               renew_claim)
    ctx = RedisStageContext(repo, job.id, heartbeat)
    state, message, error, artifacts = JobState.FAILED, "", None, None
    try:
        with heartbeat, job_scratch(settings, job.id, owner) as scratch:
            options = parse_options(episode.options)  # validated at submit; again here, as stored
            episode_dir = (materialize_episode(episode, episode_store, Path(scratch), settings)
                           if reads_media(job.stage) else None)
            work_dir = Path(scratch) / "work"
            work_dir.mkdir()
            run = StageRun(store=episode_store, ctx=ctx, work_dir=work_dir, episode_dir=episode_dir)
            artifacts = run_stage(job.stage, run, options)
        state, message = JobState.SUCCEEDED, f"stage {job.stage.value} succeeded"
    except Cancelled:
        state, message = JobState.CANCELLED, "cancelled by the user"
    except TRANSIENT_ERRORS:
        # The job stays running without a lease: the task's retry runs it again, or the reaper re-queues it.
        try:
            repo.report_progress(job.id, 0.0, "transient failure: retrying")
        except TRANSIENT_ERRORS:
            log.warning("job %s: could not record the transient failure", job.id)
        raise
    except Sitcoms3dError as exc:
        error = JobError(code=exc.code, message=exc.message)
        message = exc.message
    except Exception as exc:  # noqa: BLE001 - recorded on the job, never lost in a worker log only
        log.exception("job %s failed", job.id)
        error = JobError(code=ErrorCode.INTERNAL, message=f"{type(exc).__name__}: {exc}")
        message = "internal error"
    if heartbeat.lost.is_set():
        log.warning("job %s: another worker took it over; leaving its record to that worker", job.id)
        return JobState.RUNNING
    repo.finish(job.id, state, message, error=error, artifacts=artifacts)
    if job.parent_id:
        finish_pipeline(repo, job.parent_id, enqueue)
    return state
