"""The Celery app shared by the API (which only sends tasks by name) and the stage workers.

JSON only (never pickle), late acks with prefetch 1 so a crashed worker's task is re-delivered. Redis re-delivers
a task whose claim is older than `visibility_timeout_s`; a running task renews its claim with each lease heartbeat
(`renew_claim`), so a long stage keeps it while a dead worker's task comes back within about a minute.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable

import redis
from celery import Celery
from kombu.transport.redis import PRIORITY_STEPS, Channel

from shared.config import Settings
from shared.contracts.jobs import JobRecord, Stage

# kombu's Redis transport: the sorted set of delivered, unacknowledged messages scored by delivery time, and the hash
# of those messages by delivery tag.
UNACKED_INDEX_KEY = "unacked_index"
UNACKED_KEY = Channel.unacked_key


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
        broker_transport_options={
            "visibility_timeout": settings.visibility_timeout_s,
            "unacked_index_key": UNACKED_INDEX_KEY,
            # sweep for expired claims every interval (kombu otherwise scans on every 10th of its 10 s ticks)
            "unacked_restore_interval": settings.unacked_restore_interval_s,
            "unacked_restore_throttle": 1,
            # a worker killed during a sweep holds its mutex this long at most
            "unacked_mutex_expire": max(10, 2 * settings.unacked_restore_interval_s),
        },
        broker_connection_retry_on_startup=True,
        broker_connection_max_retries=None,  # a worker outlives a Redis restart, however long
        worker_cancel_long_running_tasks_on_connection_loss=False,  # the job's lease, not the connection, rules
        task_routes={task_name(s): {"queue": s.value} for s in Stage},
        worker_hijack_root_logger=False,
    )
    return app


def renew_claim(broker: redis.Redis, delivery_tag: str) -> None:
    """Push back the redelivery of a task still running: its unacked entry counts as delivered now. XX: an
    acknowledged (removed) entry is never re-added."""
    broker.zadd(UNACKED_INDEX_KEY, {delivery_tag: time.time()}, xx=True)


def message_task_id(raw: bytes) -> str | None:
    """The task id of a raw kombu message: a queued one is the message's JSON, an unacknowledged one the JSON of
    [message, exchange, routing key]; Celery's protocol 2 puts the id in the message's headers. None if the bytes
    are not such a message."""
    try:
        doc = json.loads(raw)
    except ValueError:
        return None
    if isinstance(doc, list) and doc:
        doc = doc[0]
    headers = doc.get("headers") if isinstance(doc, dict) else None
    task_id = headers.get("id") if isinstance(headers, dict) else None
    return task_id if isinstance(task_id, str) else None


def tasks_in_broker(broker: redis.Redis, stages: Iterable[Stage], task_ids: Iterable[str]) -> set[str]:
    """Which of `task_ids` have a message in the broker: waiting in one of the stages' queues (any priority list) or
    delivered and not yet acknowledged (running, or held by a worker until its retry countdown ends). Each message is
    decoded once, so a pass costs one read of the queues whatever the number of ids asked about."""
    wanted = set(task_ids)
    if not wanted:
        return set()
    lists = [s.value if not p else f"{s.value}{Channel.sep}{p}" for s in set(stages) for p in PRIORITY_STEPS]
    with broker.pipeline(transaction=False) as pipe:
        for key in lists:
            pipe.lrange(key, 0, -1)
        pipe.hvals(UNACKED_KEY)
        batches = pipe.execute()
    return wanted & {message_task_id(raw) for batch in batches for raw in batch}


def enqueue(app: Celery, job: JobRecord) -> None:
    assert job.stage is not None
    app.send_task(task_name(job.stage), args=[job.id], queue=job.stage.value, task_id=job.id)


def revoke(app: Celery, job_id: str) -> None:
    app.control.revoke(job_id)
