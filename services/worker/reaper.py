"""The reaper: finds stage jobs left `running` with no live lease (their worker died, their task was lost) and
re-queues them, or fails them with `attempts_exhausted` once they were started `max_job_attempts` times; and stage
jobs left `queued` whose task message is in no queue and held by no worker (the broker lost it in a restart, or it
was acknowledged and dropped), whose task it sends again, or fails with `attempts_exhausted` after
`max_job_attempts` re-sends.

Every worker process runs it in a background thread (`ReaperThread`, started by services.worker.celery_worker), and
one of them at a time has the turn (JobRepository.claim_reaper_turn, taken over when its holder stops renewing it):
a pass reads every queued message, so N workers would read the queues N times. Were two to pass at once (a turn
that lapsed during a long pass), it is still safe: each re-queue or re-send is one atomic claim, made once.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable

import redis
from pydantic import Field

from services.worker.runner import Enqueue, finish_pipeline, give_up, worker_identity
from services.worker.sweep import sweep
from services.worker.webhooks import deliver_due
from shared.config import Settings
from shared.contracts.jobs import JobError, JobRecord, JobState, utcnow
from shared.errors import ErrorCode
from shared.jobs.queue import tasks_in_broker
from shared.jobs.repository import JobNotFound, JobRepository
from shared.stage_contract import StrictModel
from shared.store.base import ObjectStore

log = logging.getLogger(__name__)


class ReapReport(StrictModel):
    requeued: list[str] = Field(default_factory=list)
    failed: list[str] = Field(default_factory=list)
    resent: list[str] = Field(default_factory=list)  # queued jobs whose lost task was sent again


# Which of the given stage jobs' tasks the broker holds (shared.jobs.queue.tasks_in_broker on the broker's client).
BrokerLookup = Callable[[list[JobRecord]], set[str]]


def broker_lookup(broker: redis.Redis) -> BrokerLookup:
    return lambda jobs: tasks_in_broker(broker, {j.stage for j in jobs if j.stage}, [j.id for j in jobs])


def reap(repo: JobRepository, settings: Settings, enqueue: Enqueue, orphaned_since: dict[str, float]
         ) -> ReapReport:
    """One pass. A job is taken only once it has been seen without a lease for `lease_ttl_s` (`orphaned_since`,
    kept between passes): a live worker whose lease lapsed during a Redis outage takes it again meanwhile."""
    report = ReapReport()
    running = repo.running_job_ids()
    for gone in set(orphaned_since) - set(running):
        del orphaned_since[gone]
    jobs, holders = repo.get_jobs(running), repo.lease_holders(running)
    for job_id in running:
        job = jobs.get(job_id)
        if job is None:
            continue
        if job.state != JobState.RUNNING or holders[job_id] is not None:
            orphaned_since.pop(job_id, None)
            continue
        now = time.monotonic()  # when this job was seen without a lease: the calls before may have retried long
        if now - orphaned_since.setdefault(job_id, now) < settings.lease_ttl_s:
            continue
        del orphaned_since[job_id]
        if job.attempts >= settings.max_job_attempts:
            if give_up(repo, job, enqueue):
                report.failed.append(job_id)
                repo.count_event("reaper_gave_up")
            continue
        requeued = repo.requeue_orphan(job_id, f"re-queued after attempt {job.attempts}: its worker stopped "
                                               "renewing the lease")
        if requeued is not None:
            enqueue(requeued)
            report.requeued.append(job_id)
            repo.count_event("reaper_requeue")
    if report.requeued or report.failed:
        log.warning("reaper: re-queued %s, failed %s", report.requeued, report.failed)
    return report


def resend_lost(repo: JobRepository, settings: Settings, enqueue: Enqueue, in_broker: BrokerLookup,
                missing_since: dict[str, float]) -> ReapReport:
    """One pass over the queued jobs whose task was sent at least `lease_ttl_s` ago. One whose message the broker
    holds nowhere is sent again once it was seen so in passes `lease_ttl_s` apart (`missing_since`, kept between
    passes; a message is out of the broker's sight only for the moment a worker moves it from the queue to its
    unacknowledged set); after `max_job_attempts` re-sends it is failed instead."""
    report = ReapReport()
    sent = repo.dispatched_before(time.time() - settings.lease_ttl_s)
    for gone in set(missing_since) - set(sent):
        del missing_since[gone]
    queued: list[JobRecord] = []
    jobs = repo.get_jobs(list(sent))  # each record read once, in batches
    for job_id in sent:
        job = jobs.get(job_id)
        if job is None:
            repo.undispatch(job_id)
            continue
        if job.state != JobState.QUEUED:  # left the queue after the index was read
            missing_since.pop(job_id, None)
            if job.state.terminal:  # never queued again: its entry would be read on every pass for ever
                repo.undispatch(job_id)
            continue
        queued.append(job)
    present = in_broker(queued)
    now = time.monotonic()
    for job in queued:
        if job.id in present:
            missing_since.pop(job.id, None)
            continue
        if now - missing_since.setdefault(job.id, now) < settings.lease_ttl_s:
            continue
        del missing_since[job.id]
        try:
            if repo.get_job(job.id).state != JobState.QUEUED:  # a worker took it since: its message was in flight
                continue
        except JobNotFound:
            continue
        resends = repo.claim_resend(job.id, sent[job.id])
        if resends is None:  # another reaper did it
            continue
        if resends > settings.max_job_attempts:
            error = JobError(code=ErrorCode.ATTEMPTS_EXHAUSTED,
                             message=f"its task message was lost {resends} times while it waited in the queue")

            def fail_if_queued(record: JobRecord, error: JobError = error) -> None:  # a worker may take it meanwhile
                if record.state == JobState.QUEUED:
                    record.state, record.message, record.error = JobState.FAILED, "its task was lost", error
                    record.finished_at = utcnow()

            failed = repo.update_job(job.id, fail_if_queued)
            if failed.state == JobState.FAILED and failed.error == error:
                if failed.parent_id:
                    finish_pipeline(repo, failed.parent_id, enqueue)
                report.failed.append(job.id)
                repo.count_event("reaper_gave_up")
            continue
        log.warning("job %s: queued, but its task is in no queue and held by no worker: sending it again", job.id)
        enqueue(job)
        report.resent.append(job.id)
        repo.count_event("reaper_resend")
    return report


class ReaperThread:
    """Every `settings.reap_interval_s` until stopped: `reap` and `resend_lost` (given the broker lookup) while this
    reaper has the turn, the due webhook deliveries, and every `sweep_interval_s` the sweep of crash left-overs
    (given the store); a failed pass (Redis down) is retried next time."""

    def __init__(self, repo: JobRepository, settings: Settings, enqueue: Enqueue, store: ObjectStore | None = None,
                 in_broker: BrokerLookup | None = None) -> None:
        self.repo, self.settings, self.enqueue, self.store, self.in_broker = repo, settings, enqueue, store, in_broker
        self.owner = worker_identity()
        self._turn_ttl_s = max(2, math.ceil(2 * settings.reap_interval_s + 1))  # one missed pass keeps it
        self._next_sweep = time.monotonic() + settings.reap_interval_s
        self._orphaned_since: dict[str, float] = {}
        self._missing_since: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sitcoms3d-reaper", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.settings.reap_interval_s):
            self._pass()

    def _has_turn(self) -> bool:
        try:
            mine = self.repo.claim_reaper_turn(self.owner, self._turn_ttl_s)
        except Exception:  # noqa: BLE001 - Redis down: no pass now
            log.exception("reaper: could not claim the turn")
            mine = False
        if not mine:  # what this reaper saw is stale by the time it has the turn again
            self._orphaned_since.clear()
            self._missing_since.clear()
        return mine

    def _pass(self) -> None:
        if self._has_turn():
            try:
                reap(self.repo, self.settings, self.enqueue, self._orphaned_since)
            except Exception:  # noqa: BLE001 - the next pass tries again
                log.exception("reaper pass failed")
            if self.in_broker is not None:
                try:
                    resend_lost(self.repo, self.settings, self.enqueue, self.in_broker, self._missing_since)
                except Exception:  # noqa: BLE001
                    log.exception("lost-task pass failed")
        try:
            deliver_due(self.repo, self.settings)
        except Exception:  # noqa: BLE001
            log.exception("webhook pass failed")
        if self.store is not None and time.monotonic() >= self._next_sweep:
            self._next_sweep = time.monotonic() + self.settings.sweep_interval_s
            try:
                sweep(self.settings, self.repo, self.store)
            except Exception:  # noqa: BLE001
                log.exception("sweep pass failed")

    def start(self) -> "ReaperThread":
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop, and hand the turn on at once (another worker's reaper takes it at its next pass)."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=5)
        try:
            self.repo.release_reaper_turn(self.owner)
        except Exception:  # noqa: BLE001 - it lapses by itself
            log.warning("reaper: could not release the turn; it lapses in %d s", self._turn_ttl_s)
