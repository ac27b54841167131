"""Celery adapter: one task per stage, each a thin call into runner.run_job. Start with
`sitcoms3d worker --queue sfm` (which runs `celery -A services.worker.celery_worker worker -Q sfm`)."""

from __future__ import annotations

from functools import lru_cache

from celery import Celery

from services.worker.runner import TRANSIENT_ERRORS, run_job
from shared.config import Settings
from shared.contracts.jobs import JobRecord, Stage
from shared.jobs.queue import enqueue, make_celery, task_name
from shared.jobs.repository import JobRepository
from shared.store import build_store


class WorkerServices:
    """The worker process's long-lived clients, built once per process from the environment."""

    def __init__(self, settings: Settings, app: Celery) -> None:
        self.settings = settings
        self.app = app
        self.repo = JobRepository.from_url(settings.redis_url)
        self.store = build_store(settings)

    def enqueue(self, job: JobRecord) -> None:
        enqueue(self.app, job)


def create_app(settings: Settings | None = None) -> Celery:
    settings = settings or Settings()
    app = make_celery(settings)

    @lru_cache(maxsize=1)
    def services() -> WorkerServices:
        return WorkerServices(settings, app)

    for stage in Stage:
        def run(self, job_id: str, _stage: Stage = stage) -> str:
            svc = services()
            return run_job(job_id, svc.settings, svc.repo, svc.store, svc.enqueue).value

        app.task(run, name=task_name(stage), bind=True, autoretry_for=TRANSIENT_ERRORS, retry_backoff=5,
                 retry_backoff_max=300, retry_jitter=True, max_retries=5)
    return app


app = create_app()
