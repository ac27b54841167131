"""Delivery that survives crashes, with real processes: Celery workers SIGKILLed mid-SfM, a Redis server killed and
restarted mid-job, a running job whose task was lost, a queued job whose task message vanished. Each against a
private redis-server (tests/redis_server.py), short leases (seconds), and a small synthetic episode."""

from __future__ import annotations

import shutil
import time

import pytest

from services.worker.reaper import broker_lookup, resend_lost
from shared.contracts import artifacts as keys
from shared.contracts.jobs import JobState, Stage
from shared.errors import ErrorCode
from shared.jobs.queue import enqueue, make_celery, tasks_in_broker
from shared.synthetic import generate_episode
from tests.worker.worker_cluster import FAST_SFM, SMALL_EPISODE, TERMINAL, Cluster


@pytest.fixture(scope="module")
def small_episode(tmp_path_factory):
    """12 frames of 320x240 in 4 shots: SfM registers them all in about 20 s on a loaded 2-core machine."""
    return generate_episode(tmp_path_factory.mktemp("crash") / "episode", SMALL_EPISODE)


@pytest.fixture
def episode_folder(small_episode):
    def make(cluster: Cluster, name: str = "ep"):
        folder = cluster.episodes / name
        shutil.copytree(small_episode.root, folder, ignore=shutil.ignore_patterns("ground_truth"))
        return folder
    return make


def assert_clean_finish(cluster: Cluster, episode, sfm_id: str, attempts: int, marker: str = keys.CAMERAS) -> None:
    sfm = cluster.repo.get_job(sfm_id)
    assert sfm.state == JobState.SUCCEEDED and sfm.attempts == attempts, sfm
    # the stage is settled first, then its worker settles the pipeline: wait for that second write
    assert cluster.wait(episode.pipeline_job_id, TERMINAL, 30).state == JobState.SUCCEEDED
    assert cluster.repo.running_job_ids() == []
    assert cluster.repo.lease_holder(sfm_id) is None
    assert marker in sfm.artifacts
    assert cluster.leftovers(episode) == {"unlisted": [], "missing": []}


def test_sigkilled_worker_is_replaced_after_its_lease_lapsed(tmp_path, episode_folder):
    with Cluster(tmp_path) as cluster:
        first = cluster.start_worker("ingest,sfm")
        episode, (_, _, sfm) = cluster.submit(episode_folder(cluster), [Stage.SFM], FAST_SFM)
        cluster.wait_running(sfm.id, 60, min_progress=0.05)
        first.kill()
        killed_at = time.time()
        time.sleep(cluster.settings.lease_ttl_s + 1)
        assert cluster.repo.get_job(sfm.id).state == JobState.RUNNING and cluster.repo.lease_holder(sfm.id) is None
        second = cluster.start_worker("ingest,sfm")
        cluster.wait(sfm.id, TERMINAL, 90)
        # within the lease timeout (+ the visibility timeout, its claim) + the stage's own time
        assert time.time() - killed_at < 90
        assert_clean_finish(cluster, episode, sfm.id, attempts=2)
        # the running task renewed its broker claim: its message was not handed out again while it ran
        time.sleep(cluster.settings.visibility_timeout_s + 2)
        assert "nothing to do" not in second.text() and "leased by" not in second.text()


def test_new_worker_started_before_the_dead_lease_lapses_still_completes_the_job(tmp_path, episode_folder):
    # The task comes back (visibility 3 s) while the dead worker's lease still lives (12 s): the new worker must
    # neither run it twice nor stand back and drop it; it retries until the lease lapses, then takes over.
    with Cluster(tmp_path, lease_ttl_s=12, visibility_timeout_s=3, reap_interval_s=60) as cluster:
        first = cluster.start_worker("ingest,sfm")
        second = cluster.start_worker("ingest,sfm")
        episode, (_, _, sfm) = cluster.submit(episode_folder(cluster), [Stage.SFM], FAST_SFM)
        cluster.wait_running(sfm.id, 60, min_progress=0.05)
        holder = cluster.repo.lease_holder(sfm.id)
        victim, survivor = (first, second) if cluster.holder_of(sfm.id) is first else (second, first)
        victim.kill()
        assert cluster.repo.lease_holder(sfm.id) == holder  # the dead worker's lease lives on for now
        cluster.wait(sfm.id, TERMINAL, 90)
        assert "leased by" in survivor.text()  # the re-delivered copy met the live lease and retried
        assert_clean_finish(cluster, episode, sfm.id, attempts=2)


def test_redis_restarted_mid_job_loses_no_record_and_the_job_completes(tmp_path, episode_folder):
    with Cluster(tmp_path) as cluster:
        cluster.start_worker("ingest,sfm")
        episode, jobs = cluster.submit(episode_folder(cluster), [Stage.SFM], FAST_SFM)
        queued_episode, queued_jobs = cluster.submit(episode_folder(cluster, "ep2"), [Stage.SFM], FAST_SFM)
        cluster.wait_running(jobs[-1].id, 60, min_progress=0.05)
        cluster.redis.restart(down_s=7)
        cluster.wait(jobs[-1].id, TERMINAL, 120)
        cluster.wait(queued_jobs[-1].id, TERMINAL, 120)
        for ep, js in ((episode, jobs), (queued_episode, queued_jobs)):
            assert cluster.repo.get_episode(ep.id).stage_job_ids == ep.stage_job_ids
            assert [j.id for j in cluster.repo.list_jobs(ep.id)[0]] == [j.id for j in js]
            sfm = cluster.repo.get_job(js[-1].id)
            # the running job rode out the outage: one attempt, not a re-run
            assert sfm.state == JobState.SUCCEEDED and sfm.attempts == 1, sfm
            assert cluster.leftovers(ep) == {"unlisted": [], "missing": []}
        assert cluster.repo.running_job_ids() == []


def test_reaper_requeues_a_running_job_whose_task_is_gone_and_fails_one_out_of_attempts(tmp_path, episode_folder):
    with Cluster(tmp_path, max_job_attempts=2) as cluster:
        # two jobs left running by a dead worker whose task vanished (no lease, no message): one on its first
        # attempt, one that has used up its attempts
        orphans = []
        for name in ("ep1", "ep2"):
            episode, jobs = cluster.submit(episode_folder(cluster, name), [Stage.INGEST])
            cluster.repo.r.delete("ingest")  # the queued task is lost
            orphans.append((episode, jobs[1]))
        for i, (_, job) in enumerate(orphans):
            for _ in range(i + 1):
                cluster.repo.mark_running(job.id, "running on a worker that died")
        assert set(cluster.repo.running_job_ids()) == {j.id for _, j in orphans}
        cluster.start_worker("ingest,sfm")
        (ep1, job1), (ep2, job2) = orphans
        failed = cluster.wait(job2.id, TERMINAL, 30)
        assert failed.state == JobState.FAILED and failed.error.code == ErrorCode.ATTEMPTS_EXHAUSTED
        assert cluster.wait(ep2.pipeline_job_id, TERMINAL, 10).state == JobState.FAILED
        cluster.wait(job1.id, TERMINAL, 90)
        assert_clean_finish(cluster, ep1, job1.id, attempts=2, marker=keys.FRAMES_INDEX)


def test_a_queued_job_whose_task_message_vanished_is_sent_again_and_runs(tmp_path, episode_folder):
    # The broker lost the message while the record says `queued` (a Redis restart without AOF, or a message
    # acknowledged and dropped): no worker would ever see the job. A worker's reaper must find and re-send it.
    with Cluster(tmp_path, lease_ttl_s=3, reap_interval_s=1) as cluster:
        episode, (_, ingest) = cluster.submit(episode_folder(cluster), [Stage.INGEST])
        waiting, (_, later) = cluster.submit(episode_folder(cluster, "ep2"), [Stage.INGEST])
        assert tasks_in_broker(cluster.repo.r, [Stage.INGEST], [ingest.id, later.id]) == {ingest.id, later.id}
        cluster.repo.r.lrem("ingest", 0, next(m for m in cluster.repo.r.lrange("ingest", 0, -1)
                                                 if ingest.id.encode() in m))
        assert tasks_in_broker(cluster.repo.r, [Stage.INGEST], [ingest.id, later.id]) == {later.id}
        cluster.start_worker("ingest")
        job = cluster.wait(ingest.id, TERMINAL, 90)
        assert job.state == JobState.SUCCEEDED and job.attempts == 1, job
        assert cluster.wait(later.id, TERMINAL, 60).attempts == 1
        for ep in (episode, waiting):
            assert cluster.wait(ep.pipeline_job_id, TERMINAL, 30).state == JobState.SUCCEEDED
            assert cluster.leftovers(ep) == {"unlisted": [], "missing": []}
        assert cluster.repo.stats().get("event|reaper_resend") == 1  # the lost one only, once


def test_a_task_lost_every_time_is_failed_after_max_attempts_resends(tmp_path, episode_folder):
    with Cluster(tmp_path, max_job_attempts=2) as cluster:  # no worker: every message is dropped by hand
        repo, settings = cluster.repo, cluster.settings
        celery = make_celery(settings)
        episode, (pipe, ingest, sfm) = cluster.submit(episode_folder(cluster), [Stage.SFM])
        in_broker, missing, sent = broker_lookup(repo.r), {}, []

        def send(job):
            sent.append(job.id)
            enqueue(celery, job)

        def sent_long_ago() -> None:
            repo.r.zadd(repo._key("dispatched"), {ingest.id: time.time() - 60}, xx=True)

        sent_long_ago()
        assert resend_lost(repo, settings, send, in_broker, missing).resent == []  # its message is in the queue
        for resend in range(1, 4):
            repo.r.delete("ingest")
            sent_long_ago()
            assert resend_lost(repo, settings, send, in_broker, missing).resent == []  # missing: seen once
            missing[ingest.id] -= settings.lease_ttl_s  # ... and again a lease TTL later
            report = resend_lost(repo, settings, send, in_broker, missing)
            if resend <= settings.max_job_attempts:
                assert report.resent == [ingest.id] and report.failed == []
                assert tasks_in_broker(repo.r, [Stage.INGEST], [ingest.id]) == {ingest.id}
        assert report.failed == [ingest.id] and sent == [ingest.id] * 2  # sfm, never sent, was never looked for
        job = repo.get_job(ingest.id)
        assert job.state == JobState.FAILED and job.error.code == ErrorCode.ATTEMPTS_EXHAUSTED, job
        assert repo.get_job(pipe.id).state == JobState.FAILED and repo.get_job(sfm.id).state == JobState.CANCELLED
        assert repo.dispatched_before(time.time()) == {}


def test_a_finished_job_left_in_the_dispatched_index_is_dropped_from_it(tmp_path, episode_folder):
    # finish_pipeline can mark a job dispatched just as a worker takes it: once it has finished, the reaper must
    # not keep reading its entry on every pass
    with Cluster(tmp_path) as cluster:  # no worker
        repo, settings = cluster.repo, cluster.settings
        _, (_, ingest) = cluster.submit(episode_folder(cluster), [Stage.INGEST])

        def succeed(record) -> None:
            record.state = JobState.SUCCEEDED

        repo.update_job(ingest.id, succeed)
        repo.r.zadd(repo._key("dispatched"), {ingest.id: time.time() - 60})  # the stale entry
        report = resend_lost(repo, settings, lambda job: None, broker_lookup(repo.r), {})
        assert report.resent == [] and report.failed == []
        assert ingest.id not in repo.dispatched_before(time.time())
