"""The reaper: finds stage jobs left `running` with no live lease (their worker died, their task was lost) and
re-queues them, or fails them with `attempts_exhausted` once they were started `max_job_attempts` times.

Every worker process runs it in a background thread (`ReaperThread`, started by services.worker.celery_worker);
several reapers at once are safe: each re-queue is one atomic transition, so a job is re-queued once.
"""

from __future__ import annotations

import logging
import threading
import time

from pydantic import Field

from services.worker.runner import Enqueue, give_up
from services.worker.sweep import sweep
from services.worker.webhooks import deliver_due
from shared.config import Settings
from shared.contracts.jobs import JobState
from shared.jobs.repository import JobNotFound, JobRepository
from shared.stage_contract import StrictModel
from shared.store.base import ObjectStore

log = logging.getLogger(__name__)


class ReapReport(StrictModel):
    requeued: list[str] = Field(default_factory=list)
    failed: list[str] = Field(default_factory=list)


def reap(repo: JobRepository, settings: Settings, enqueue: Enqueue, orphaned_since: dict[str, float]
         ) -> ReapReport:
    """One pass. A job is taken only once it has been seen without a lease for `lease_ttl_s` (`orphaned_since`,
    kept between passes): a live worker whose lease lapsed during a Redis outage takes it again meanwhile."""
    report = ReapReport()
    running = repo.running_job_ids()
    for gone in set(orphaned_since) - set(running):
        del orphaned_since[gone]
    for job_id in running:
        try:
            job = repo.get_job(job_id)
        except JobNotFound:
            continue
        if job.state != JobState.RUNNING or repo.lease_holder(job_id) is not None:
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


class ReaperThread:
    """Runs `reap` and the due webhook deliveries every `settings.reap_interval_s`, and the sweep of crash left-overs every `sweep_interval_s` (given
    the store), until stopped; a failed pass (Redis down) is retried next time."""

    def __init__(self, repo: JobRepository, settings: Settings, enqueue: Enqueue, store: ObjectStore | None = None
                 ) -> None:
        self.repo, self.settings, self.enqueue, self.store = repo, settings, enqueue, store
        self._next_sweep = time.monotonic() + settings.reap_interval_s
        self._orphaned_since: dict[str, float] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sitcoms3d-reaper", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.settings.reap_interval_s):
            try:
                reap(self.repo, self.settings, self.enqueue, self._orphaned_since)
            except Exception:  # noqa: BLE001 - the next pass tries again
                log.exception("reaper pass failed")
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
        self._stop.set()
        self._thread.join(timeout=5)
