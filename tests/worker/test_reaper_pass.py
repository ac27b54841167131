"""The reaper's cost against a deep queue (review finding 5): each broker message decoded once per pass, and one
reaper at a time doing the passes, against a private redis-server."""

from __future__ import annotations

import time

import pytest

from services.worker.reaper import ReaperThread, broker_lookup
from shared.config import Settings
from shared.contracts.jobs import JobRecord, Stage
from shared.jobs.queue import UNACKED_KEY, enqueue, make_celery, message_task_id, tasks_in_broker
from shared.jobs.repository import JobRepository, new_id
from tests.worker.redis_server import RedisServer


@pytest.fixture
def server(tmp_path):
    with RedisServer(tmp_path) as s:
        s_repo = JobRepository.from_url(s.url)
        s_repo.r.config_set("appendfsync", "no")  # filling a queue is not what these tests time
        yield s


def stage_job(stage: Stage = Stage.INGEST) -> JobRecord:
    return JobRecord(id=new_id("job"), tenant="t", episode_id=new_id("ep"), kind="stage", stage=stage)


def test_the_broker_lookup_of_10000_queued_tasks_decodes_each_message_once(server):
    """10,000 real Celery messages waiting and 10,000 jobs asked about (a backlog sent long ago): the old lookup
    searched every message for every id (10^8 byte searches, minutes here); decoding each once takes well under a
    second. Found exactly: the queued ones, one held unacknowledged by a worker, none of the absent ones."""
    repo = JobRepository.from_url(server.url)
    settings = Settings(redis_url=server.url)
    template = stage_job()
    enqueue(make_celery(settings), template)
    raw = repo.r.lrange(Stage.INGEST.value, 0, -1)[0]
    assert message_task_id(raw) == template.id
    repo.r.delete(Stage.INGEST.value)
    ids = [new_id("job") for _ in range(10_000)]
    with repo.r.pipeline(transaction=False) as pipe:  # copies of the real message, each for its own job
        for job_id in ids[1:]:
            pipe.lpush(Stage.INGEST.value, raw.replace(template.id.encode(), job_id.encode()))
        pipe.execute()
    unacked = f'[{raw.replace(template.id.encode(), ids[0].encode()).decode()}, "", "ingest"]'
    repo.r.hset(UNACKED_KEY, "tag-0", unacked)
    absent = [new_id("job") for _ in range(100)]
    t0 = time.perf_counter()
    found = tasks_in_broker(repo.r, [Stage.INGEST, Stage.SFM], ids + absent)
    seconds = time.perf_counter() - t0
    assert found == set(ids)
    assert seconds < 5.0, f"{seconds:.1f} s for one lookup"  # ~0.2 s quiet; the old search took minutes


def test_message_task_id_reads_celery_messages_only():
    assert message_task_id(b'{"headers": {"id": "job_1", "task": "x"}, "body": "W10="}') == "job_1"
    assert message_task_id(b'[{"headers": {"id": "job_2"}}, "", "sfm"]') == "job_2"
    for junk in (b"not json", b"[]", b'{"headers": "x"}', b'{"headers": {"id": 3}}', b'"job_1"'):
        assert message_task_id(junk) is None


def test_one_reaper_at_a_time_has_the_turn_and_hands_it_on(server):
    repo = JobRepository.from_url(server.url)
    settings = Settings(redis_url=server.url, reap_interval_s=1.0)
    looked: list[str] = []

    def lookup_by(name: str):
        inner = broker_lookup(repo.r)

        def lookup(jobs):
            looked.append(name)
            return inner(jobs)
        return lookup

    a, b = (ReaperThread(repo, settings, lambda job: None, None, lookup_by(n)) for n in "ab")
    for _ in range(3):
        a._pass()
        b._pass()
    assert looked == ["a"] * 3  # b never read the queues while a held the turn
    a.stop()  # a worker shutting down hands the turn on
    b._pass()
    assert looked[-1] == "b"
    a_again = ReaperThread(repo, settings, lambda job: None, None, lookup_by("c"))
    a_again._pass()
    assert looked[-1] == "b"  # b holds it now
    repo.r.delete(repo._key("reaper"))  # b died: its turn lapsed (as the key's TTL would)
    a_again._pass()
    assert looked[-1] == "c"
    assert 0 < repo.r.ttl(repo._key("reaper")) <= a_again._turn_ttl_s
