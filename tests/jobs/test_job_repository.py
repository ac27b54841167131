from __future__ import annotations

import threading
import time

import pytest

from shared.contracts.jobs import EpisodeRecord, EpisodeSource, IdempotencyClaim, JobRecord, JobState, Stage
from shared.jobs.repository import JobNotFound, JobRepository, new_id
from tests.conftest import TEST_REDIS_URL


@pytest.fixture
def repo(redis_client, namespace) -> JobRepository:
    return JobRepository.from_url(TEST_REDIS_URL, namespace)


def make_episode(tenant: str = "acme") -> tuple[EpisodeRecord, list[JobRecord]]:
    ep_id, pipe_id, sfm_id = new_id("ep"), new_id("job"), new_id("job")
    sfm = JobRecord(id=sfm_id, tenant=tenant, episode_id=ep_id, kind="stage", stage=Stage.SFM, parent_id=pipe_id)
    pipe = JobRecord(id=pipe_id, tenant=tenant, episode_id=ep_id, kind="pipeline", children=[sfm_id])
    ep = EpisodeRecord(id=ep_id, tenant=tenant, source=EpisodeSource(kind="folder", location="/x"),
                       stages=[Stage.SFM], pipeline_job_id=pipe_id, stage_job_ids={Stage.SFM: sfm_id})
    return ep, [pipe, sfm]


def test_records_survive_a_new_client(repo, namespace):
    ep, jobs = make_episode()
    repo.create_episode(ep, jobs)
    fresh = JobRepository.from_url(TEST_REDIS_URL, namespace)  # as after an API restart
    assert fresh.get_episode(ep.id).stage_job_ids[Stage.SFM] == jobs[1].id
    assert fresh.get_job(jobs[1].id).state == JobState.QUEUED
    page, total = fresh.list_jobs(ep.id)
    assert total == 2 and [j.id for j in page] == [jobs[0].id, jobs[1].id]


def test_an_idempotency_key_is_claimed_once_expires_and_is_released_only_by_its_owner(repo):
    first = IdempotencyClaim(episode_id="ep_1", fingerprint="f1")
    second = IdempotencyClaim(episode_id="ep_2", fingerprint="f2")
    assert repo.claim_idempotency_key("acme", "abc", first, ttl_s=60) is None
    assert repo.claim_idempotency_key("acme", "abc", second, ttl_s=60) == first
    assert repo.claim_idempotency_key("globex", "abc", second, ttl_s=60) is None  # keys are per tenant
    repo.release_idempotency_key("acme", "abc", second)  # not its claim: kept
    assert repo.claim_of("acme", "abc") == first
    assert 0 < repo.r.ttl(repo._key("tenant", "acme", "idem", "abc")) <= 60
    repo.release_idempotency_key("acme", "abc", first)
    assert repo.claim_of("acme", "abc") is None
    repo.r.set(repo._key("tenant", "acme", "idem", "old"), "ep_legacy")  # stored before claims had fingerprints
    assert repo.claim_of("acme", "old") == IdempotencyClaim(episode_id="ep_legacy", fingerprint="")


def test_tenants_do_not_see_each_other(repo):
    ep, jobs = make_episode("acme")
    repo.create_episode(ep, jobs)
    with pytest.raises(JobNotFound):
        repo.get_episode(ep.id, tenant="globex")
    with pytest.raises(JobNotFound):
        repo.get_job(jobs[1].id, tenant="globex")
    assert repo.list_episodes("globex") == ([], 0)


def test_lifecycle_and_terminal_states_are_final(repo):
    ep, jobs = make_episode()
    repo.create_episode(ep, jobs)
    jid = jobs[1].id
    running = repo.mark_running(jid)
    assert running.state == JobState.RUNNING and running.attempts == 1 and running.started_at
    repo.report_progress(jid, 0.4, "matching")
    repo.add_warning(jid, "frame x skipped")
    done = repo.finish(jid, JobState.CANCELLED, "cancelled by the user")
    late = repo.report_progress(jid, 0.9, "late report from a slow worker")
    assert late.state == JobState.CANCELLED and late.progress == done.progress
    assert late.warnings == ["frame x skipped"] and late.finished_at is not None


def test_concurrent_updates_are_not_lost(repo):
    ep, jobs = make_episode()
    repo.create_episode(ep, jobs)
    jid = jobs[1].id
    repo.mark_running(jid)

    def add(i: int) -> None:
        for k in range(10):
            repo.add_warning(jid, f"w{i}-{k}")

    threads = [threading.Thread(target=add, args=(i,)) for i in range(5)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(repo.get_job(jid).warnings) == 50


def test_lease_is_exclusive_until_released(repo):
    jid = new_id("job")
    assert repo.acquire_lease(jid, "w1", 30)
    assert not repo.acquire_lease(jid, "w2", 30)
    assert repo.renew_lease(jid, "w1", 30) and not repo.renew_lease(jid, "w2", 30)
    repo.release_lease(jid, "w2")  # not the owner: no effect
    assert not repo.acquire_lease(jid, "w2", 30)
    repo.release_lease(jid, "w1")
    assert repo.acquire_lease(jid, "w2", 30)


def test_pagination_of_episodes(repo):
    ids = []
    for _ in range(5):
        time.sleep(0.002)  # distinct creation times: the listing is ordered by them
        ep, jobs = make_episode("pager")
        repo.create_episode(ep, jobs)
        ids.append(ep.id)
    page1, total = repo.list_episodes("pager", 0, 2)
    page2, _ = repo.list_episodes("pager", 2, 2)
    assert total == 5
    assert [e.id for e in page1 + page2] == list(reversed(ids))[:4]  # newest first


def test_a_lapsed_lease_is_renewed_by_its_owner_unless_another_took_it(repo):
    jid = new_id("job")
    assert repo.acquire_lease(jid, "w1", 1)
    time.sleep(1.3)  # expired, as after a Redis outage longer than the TTL
    assert repo.lease_holder(jid) is None
    assert repo.renew_lease(jid, "w1", 30) and repo.lease_holder(jid) == "w1"
    repo.r.delete(repo._key("job", jid, "lease"))
    assert repo.acquire_lease(jid, "w2", 30)
    assert not repo.renew_lease(jid, "w1", 30) and repo.lease_holder(jid) == "w2"


def test_running_stage_jobs_are_indexed_and_an_orphan_is_requeued_once(repo):
    ep, (pipe, sfm) = make_episode()
    repo.create_episode(ep, [pipe, sfm])
    assert repo.acquire_lease(sfm.id, "w1", 30)
    repo.mark_running(sfm.id)
    repo.update_job(pipe.id, lambda p: setattr(p, "state", JobState.RUNNING))
    assert repo.running_job_ids() == [sfm.id]  # stage jobs only: a pipeline holds no lease
    assert repo.requeue_orphan(sfm.id, "x") is None  # the lease lives
    repo.release_lease(sfm.id, "w1")
    got = [repo.requeue_orphan(sfm.id, "re-queued") for _ in range(3)]
    assert [g is not None for g in got] == [True, False, False]
    job = repo.get_job(sfm.id)
    assert job.state == JobState.QUEUED and job.attempts == 1 and repo.running_job_ids() == []
    repo.mark_running(sfm.id)
    repo.finish(sfm.id, JobState.SUCCEEDED)
    assert repo.running_job_ids() == []


def test_a_worker_client_rides_out_a_redis_outage(tmp_path):
    """The worker's repository retries through a Redis restart; the API's fails fast."""
    from tests.worker.redis_server import RedisServer

    with RedisServer(tmp_path) as server:
        worker = JobRepository.from_url(server.url, retry_s=20)
        api = JobRepository.from_url(server.url)
        ep, jobs = make_episode()
        worker.create_episode(ep, jobs)
        server.stop()
        with pytest.raises(Exception):
            api.get_job(jobs[1].id)
        timer = threading.Timer(3.0, server.start)
        timer.start()
        t0 = time.monotonic()
        assert worker.get_job(jobs[1].id).state == JobState.QUEUED
        assert time.monotonic() - t0 > 2.0
        timer.join()


def test_reaper_waits_a_lease_ttl_before_taking_an_orphan(repo):
    from services.worker.reaper import reap
    from shared.config import Settings

    ep, (pipe, sfm) = make_episode()
    repo.create_episode(ep, [pipe, sfm])
    repo.mark_running(sfm.id)
    settings, seen, enqueued = Settings(lease_ttl_s=2, max_job_attempts=3), {}, []
    assert reap(repo, settings, enqueued.append, seen).requeued == []  # first seen without a lease
    time.sleep(2.1)
    assert reap(repo, settings, enqueued.append, seen).requeued == [sfm.id]
    assert [j.id for j in enqueued] == [sfm.id] and repo.get_job(sfm.id).state == JobState.QUEUED
    repo.mark_running(sfm.id)
    repo.mark_running(sfm.id)  # a third start that never finished either
    reap(repo, settings, enqueued.append, seen)
    time.sleep(2.1)
    report = reap(repo, settings, enqueued.append, seen)
    job = repo.get_job(sfm.id)
    assert report.failed == [sfm.id] and job.state == JobState.FAILED and job.error.code == "attempts_exhausted"
    assert repo.get_job(pipe.id).state == JobState.FAILED and len(enqueued) == 1


def make_pipeline(repo: JobRepository, stages: tuple[Stage, ...]) -> tuple[JobRecord, list[JobRecord]]:
    """A stored episode whose pipeline runs `stages` in order; its source is never read by these tests."""
    ep_id, pipe_id = new_id("ep"), new_id("job")
    jobs = [JobRecord(id=new_id("job"), tenant="acme", episode_id=ep_id, kind="stage", stage=s, parent_id=pipe_id)
            for s in stages]
    pipe = JobRecord(id=pipe_id, tenant="acme", episode_id=ep_id, kind="pipeline", children=[j.id for j in jobs])
    ep = EpisodeRecord(id=ep_id, tenant="acme", source=EpisodeSource(kind="folder", location="/x"),
                       stages=list(stages), pipeline_job_id=pipe_id, stage_job_ids={j.stage: j.id for j in jobs})
    repo.create_episode(ep, [pipe, *jobs])
    return pipe, jobs


def test_a_redelivered_task_of_a_finished_stage_moves_the_pipeline_on(repo, tmp_path):
    """The worker died between finishing a stage and enqueueing the next: the task comes back, finds the stage
    done, and does what the dead worker did not; sending the next stage again is harmless, one running is not."""
    from services.worker.runner import run_job
    from shared.config import Settings
    from shared.store.local import LocalStore

    settings, store, enqueued = Settings(lease_ttl_s=30), LocalStore(tmp_path), []
    pipe, (ingest, sfm, nerf) = make_pipeline(repo, (Stage.INGEST, Stage.SFM, Stage.NERF))
    repo.mark_running(ingest.id)
    repo.update_job(pipe.id, lambda p: setattr(p, "state", JobState.RUNNING))
    repo.finish(ingest.id, JobState.SUCCEEDED, artifacts=["frames.json"])  # ... and the worker died here
    assert run_job(ingest.id, settings, repo, store, enqueued.append) == JobState.SUCCEEDED
    assert [j.id for j in enqueued] == [sfm.id] and repo.get_job(pipe.id).progress == 1 / 3
    assert repo.acquire_lease(sfm.id, "w1", 30)
    repo.mark_running(sfm.id)
    run_job(ingest.id, settings, repo, store, enqueued.append)  # once more, while sfm runs: nerf must wait
    assert [j.id for j in enqueued] == [sfm.id]
    repo.finish(sfm.id, JobState.SUCCEEDED, artifacts=["cameras.json"])  # ... and that worker died too
    repo.release_lease(sfm.id, "w1")
    run_job(sfm.id, settings, repo, store, enqueued.append)
    assert [j.id for j in enqueued] == [sfm.id, nerf.id]
    repo.mark_running(nerf.id)
    repo.finish(nerf.id, JobState.SUCCEEDED, artifacts=["nerf/model.ckpt"])
    assert run_job(nerf.id, settings, repo, store, enqueued.append) == JobState.SUCCEEDED
    done = repo.get_job(pipe.id)
    assert done.state == JobState.SUCCEEDED and done.artifacts == ["cameras.json", "frames.json", "nerf/model.ckpt"]
    assert len(enqueued) == 2


class LeaseTakenAfterLook(JobRepository):
    """A worker takes the job's lease just after the reaper saw it without one."""

    def lease_holders(self, job_ids: list[str], chunk: int = 1000) -> dict[str, str | None]:
        holders = super().lease_holders(job_ids, chunk)
        for job_id in job_ids:
            assert self.acquire_lease(job_id, "w2", 30)
        return holders


def test_the_reaper_does_not_fail_a_job_a_worker_leased_after_it_looked(repo, namespace):
    from services.worker.reaper import reap
    from shared.config import Settings

    racing = LeaseTakenAfterLook(repo.r, namespace)
    pipe, (sfm,) = make_pipeline(repo, (Stage.SFM,))
    for _ in range(2):
        repo.mark_running(sfm.id)
    settings, enqueued = Settings(lease_ttl_s=2, max_job_attempts=2), []
    report = reap(racing, settings, enqueued.append, {sfm.id: time.monotonic() - 10})  # seen lease-less long ago
    job = repo.get_job(sfm.id)
    assert report.failed == [] and job.state == JobState.RUNNING and job.error is None
    assert repo.running_job_ids() == [sfm.id] and repo.get_job(pipe.id).state == JobState.QUEUED
    repo.release_lease(sfm.id, "w2")  # that worker died as well: now the give-up goes through, once
    assert reap(repo, settings, enqueued.append, {sfm.id: time.monotonic() - 10}).failed == [sfm.id]
    assert reap(repo, settings, enqueued.append, {sfm.id: time.monotonic() - 10}).failed == []
    assert repo.get_job(sfm.id).error.code == "attempts_exhausted" and repo.running_job_ids() == []
    assert repo.get_job(pipe.id).state == JobState.FAILED and enqueued == []


class CancelledJustBeforeStart(JobRepository):
    """The job is cancelled (finished) between the worker's last look and its `mark_running`."""

    def mark_running(self, job_id: str, message: str = "started") -> JobRecord:
        self.finish(job_id, JobState.CANCELLED, "cancelled by the user")
        return super().mark_running(job_id, message)


def test_a_worker_stands_down_when_its_job_is_already_terminal_as_it_starts(repo, namespace, tmp_path):
    from services.worker.runner import run_job
    from shared.config import Settings
    from shared.store.local import LocalStore

    pipe, (sfm,) = make_pipeline(repo, (Stage.SFM,))
    racing, enqueued = CancelledJustBeforeStart(repo.r, namespace), []
    state = run_job(sfm.id, Settings(lease_ttl_s=30), racing, LocalStore(tmp_path), enqueued.append)
    job = repo.get_job(sfm.id)
    assert state == JobState.CANCELLED and job.attempts == 0 and job.message == "cancelled by the user"
    assert repo.get_job(pipe.id).state == JobState.QUEUED  # not revived as running by this worker
    assert repo.lease_holder(sfm.id) is None and list(tmp_path.iterdir()) == []


class SlowLeaseLook(JobRepository):
    """One lease look takes `delay_s` (Redis retrying through an outage), as in the reaper's first pass."""

    def __init__(self, client, namespace: str, slow_job: str, delay_s: float) -> None:
        super().__init__(client, namespace)
        self.slow_job, self.delay_s = slow_job, delay_s

    def lease_holder(self, job_id: str) -> str | None:
        if job_id == self.slow_job:
            self.slow_job = ""
            time.sleep(self.delay_s)
        return super().lease_holder(job_id)


def test_the_reaper_times_an_orphan_from_when_it_saw_it(repo, namespace):
    from services.worker.reaper import reap
    from shared.config import Settings

    _, (first,) = make_pipeline(repo, (Stage.SFM,))
    _, (second,) = make_pipeline(repo, (Stage.SFM,))
    for job in (first, second):
        repo.mark_running(job.id)
    settings, seen, enqueued = Settings(lease_ttl_s=2, max_job_attempts=3), {}, []
    slow = SlowLeaseLook(repo.r, namespace, slow_job=repo.running_job_ids()[0], delay_s=2.2)
    assert reap(slow, settings, enqueued.append, seen).requeued == []
    # both were seen lease-less only after the slow look returned, a moment ago: not orphans yet
    assert reap(slow, settings, enqueued.append, seen).requeued == []
    time.sleep(2.1)
    assert sorted(reap(slow, settings, enqueued.append, seen).requeued) == sorted([first.id, second.id])
