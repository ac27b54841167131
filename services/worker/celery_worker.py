"""Celery adapter: one task per stage, each a thin call into runner.run_job. Start with
`sitcoms3d worker --queue sfm` (which runs `celery -A services.worker.celery_worker worker -Q sfm`).

Each worker also runs the reaper (services.worker.reaper) in a background thread of its main process."""

from __future__ import annotations

import logging
from functools import lru_cache

import redis
from celery import Celery, Task
from celery.signals import after_setup_logger, after_setup_task_logger, worker_ready, worker_shutting_down

from services.worker.reaper import ReaperThread, broker_lookup
from services.worker.runner import TRANSIENT_ERRORS, LeaseHeld, run_job
from shared.config import Settings
from shared.contracts.jobs import JobRecord, Stage
from shared.jobs.queue import enqueue, make_celery, renew_claim, task_name
from shared.jobs.repository import JobRepository
from shared.logs import apply_format
from shared.store import build_store

log = logging.getLogger(__name__)


class WorkerServices:
    """The worker process's long-lived clients, built once per process from the environment."""

    def __init__(self, settings: Settings, app: Celery) -> None:
        self.settings = settings
        self.app = app
        self.repo = JobRepository.from_url(settings.redis_url, retry_s=settings.redis_retry_s)
        self.broker = JobRepository.from_url(settings.celery_broker(), retry_s=settings.redis_retry_s).r
        self.store = build_store(settings)

    def enqueue(self, job: JobRecord) -> None:
        enqueue(self.app, job)


def _claim_renewer(broker: redis.Redis, task: Task):
    """Renews the broker's claim on the running task's message, if the transport told us its delivery tag."""
    tag = (task.request.properties or {}).get("delivery_tag") if task.request.properties else None
    if tag is None:
        log.warning("task %s: no delivery tag: its broker claim is not renewed", task.request.id)
        return None
    return lambda: renew_claim(broker, tag)


def create_app(settings: Settings | None = None) -> Celery:
    settings = settings or Settings()
    app = make_celery(settings)

    @lru_cache(maxsize=1)
    def services() -> WorkerServices:
        return WorkerServices(settings, app)

    for stage in Stage:
        def run(self, job_id: str, _stage: Stage = stage) -> str:
            svc = services()
            try:
                return run_job(job_id, svc.settings, svc.repo, svc.store, svc.enqueue,
                               _claim_renewer(svc.broker, self)).value
            except LeaseHeld as exc:
                # Never acknowledged as done: this copy checks again once the holder's lease could have lapsed,
                # and within half a visibility timeout (a waiting copy does not renew its claim, and one that
                # waited longer would be handed out a second time).
                countdown = min(svc.settings.lease_ttl_s, svc.settings.visibility_timeout_s / 2)
                log.info("%s; retrying in %.1f s", exc, countdown)
                raise self.retry(exc=exc, countdown=countdown, max_retries=self.request.retries + 1)

        app.task(run, name=task_name(stage), bind=True, autoretry_for=TRANSIENT_ERRORS, retry_backoff=5,
                 retry_backoff_max=300, retry_jitter=True, max_retries=5)

    reapers: list[ReaperThread] = []

    @after_setup_logger.connect(weak=False)
    @after_setup_task_logger.connect(weak=False)
    def format_logs(logger: logging.Logger, **_) -> None:
        for handler in logger.handlers:
            apply_format(handler, settings.log_format)

    @worker_ready.connect(weak=False)
    def start_reaper(**_) -> None:
        svc = services()
        reapers.append(ReaperThread(svc.repo, svc.settings, svc.enqueue, svc.store, broker_lookup(svc.broker)).start())

    @worker_shutting_down.connect(weak=False)
    def stop_reaper(**_) -> None:
        for reaper in reapers:
            reaper.stop()

    return app


app = create_app()
