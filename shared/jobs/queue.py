"""The Celery app shared by the API (which only sends tasks by name) and the stage workers.

JSON only (never pickle), late acks with prefetch 1 so a crashed worker's task is re-delivered, and a
visibility timeout longer than the longest stage so Redis does not hand a running task to a second worker
(job leases in the repository guard that case too).
"""

from __future__ import annotations

from celery import Celery

from shared.config import Settings
from shared.contracts.jobs import JobRecord, Stage


def task_name(stage: Stage) -> str:
    return f"sitcoms3d.stage.{stage.value}"


def make_celery(settings: Settings) -> Celery:
    app = Celery("sitcoms3d", broker=settings.celery_broker())
    app.conf.update(
        task_serializer="json",
        accept_content=["json"],
        result_serializer="json",
        task_ignore_result=True,
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_time_limit=settings.stage_time_limit_s + 600,
        task_soft_time_limit=settings.stage_time_limit_s,
        broker_transport_options={"visibility_timeout": settings.visibility_timeout_s},
        broker_connection_retry_on_startup=True,
        task_routes={task_name(s): {"queue": s.value} for s in Stage},
        worker_hijack_root_logger=False,
    )
    return app


def enqueue(app: Celery, job: JobRecord) -> None:
    assert job.stage is not None
    app.send_task(task_name(job.stage), args=[job.id], queue=job.stage.value, task_id=job.id)


def revoke(app: Celery, job_id: str) -> None:
    app.control.revoke(job_id)
