"""StageContext backed by the job record in Redis, with a heartbeat that keeps the job's lease alive."""

from __future__ import annotations

import logging
import threading
import time

from shared.jobs.repository import JobRepository

log = logging.getLogger(__name__)


class RedisStageContext:
    def __init__(self, repo: JobRepository, job_id: str, min_interval_s: float = 0.5) -> None:
        self.repo, self.job_id, self.min_interval_s = repo, job_id, min_interval_s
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
        if not self._cancelled:
            self._cancelled = self.repo.cancel_requested(self.job_id)
        return self._cancelled


class LeaseHeartbeat:
    """Refreshes the job's lease every `ttl_s / 4` seconds while a stage runs."""

    def __init__(self, repo: JobRepository, job_id: str, owner: str, ttl_s: int) -> None:
        self.repo, self.job_id, self.owner, self.ttl_s = repo, job_id, owner, ttl_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"lease-{job_id}", daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.ttl_s / 4):
            try:
                if not self.repo.refresh_lease(self.job_id, self.owner, self.ttl_s):
                    log.error("job %s: lease lost", self.job_id)
            except Exception:  # noqa: BLE001 - a missed beat is retried on the next one
                log.exception("job %s: lease refresh failed", self.job_id)

    def __enter__(self) -> "LeaseHeartbeat":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
