"""StageContext backed by the job record in Redis, with a heartbeat that keeps the job's lease and the broker's
claim on its task alive."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from shared.jobs.repository import JobRepository

log = logging.getLogger(__name__)


class LeaseHeartbeat:
    """Renews the job's lease (and, through `renew_claim`, the broker's claim on the task) every `interval_s`.

    `lost` is set once another worker holds the lease: this worker then stops the stage (the context reports it as
    cancelled) and leaves the job's record to the new holder.
    """

    def __init__(self, repo: JobRepository, job_id: str, owner: str, ttl_s: int, interval_s: float,
                 renew_claim: Callable[[], None] | None = None) -> None:
        self.repo, self.job_id, self.owner, self.ttl_s, self.interval_s = repo, job_id, owner, ttl_s, interval_s
        self.renew_claim = renew_claim
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id}", daemon=True)

    def beat(self) -> None:
        if not self.repo.renew_lease(self.job_id, self.owner, self.ttl_s):
            log.error("job %s: lease taken over by %s: stopping", self.job_id, self.repo.lease_holder(self.job_id))
            self.lost.set()
        if self.renew_claim is not None:
            self.renew_claim()

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s) and not self.lost.is_set():
            try:
                self.beat()
            except Exception:  # noqa: BLE001 - a missed beat is retried on the next one
                log.exception("job %s: lease renewal failed", self.job_id)

    def __enter__(self) -> "LeaseHeartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


class RedisStageContext:
    def __init__(self, repo: JobRepository, job_id: str, lease: LeaseHeartbeat | None = None,
                 min_interval_s: float = 0.5) -> None:
        self.repo, self.job_id, self.lease, self.min_interval_s = repo, job_id, lease, min_interval_s
        self._last_write = 0.0
        self._last_fraction = -1.0
        self._cancelled = False

    def progress(self, fraction: float, message: str) -> None:
        now = time.monotonic()
        if now - self._last_write < self.min_interval_s and fraction - self._last_fraction < 0.05:
            return
        self._last_write, self._last_fraction = now, fraction
        self.repo.report_progress(self.job_id, fraction, message)

    def warn(self, message: str) -> None:
        log.warning("job %s: %s", self.job_id, message)
        self.repo.add_warning(self.job_id, message)

    def cancelled(self) -> bool:
        """True once the user cancelled the job, or once this worker lost its lease to another one."""
        if self.lease is not None and self.lease.lost.is_set():
            return True
        if not self._cancelled:
            self._cancelled = self.repo.cancel_requested(self.job_id)
        return self._cancelled
