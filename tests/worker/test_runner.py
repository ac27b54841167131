"""The worker's job runner (without Celery): failures are typed and recorded, transient ones re-raised,
pipelines settle, stages work against the S3 backend, and the Celery app is configured for long jobs."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from services.api.services.episodes import new_episode_records
from services.pipeline.options import PipelineOptions, parse_options
from services.pipeline.registry import plan_stages
from services.worker.runner import run_job
from shared.config import Settings, TenantSources
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.jobs import EpisodeSource, JobState, Stage
from shared.errors import ErrorCode, TransientError
from shared.jobs.queue import make_celery
from shared.jobs.repository import JobRepository
from shared.store.base import PrefixedStore
from shared.store.local import LocalStore
from tests.conftest import TEST_REDIS_URL, folder_roots


@pytest.fixture
def repo(redis_client, namespace) -> JobRepository:
    return JobRepository.from_url(TEST_REDIS_URL, namespace)


def submit(repo: JobRepository, folder: Path, stages=(Stage.SFM,), options=None):
    """An episode as the API makes it: the requested stages and those they require, one job each."""
    episode, jobs = new_episode_records("acme", EpisodeSource(kind="folder", location=str(folder)),
                                        plan_stages(stages), parse_options(options))
    repo.create_episode(episode, jobs)
    return episode, jobs


def folder_settings(root: Path) -> Settings:
    """Settings under which acme may read the folders under `root`."""
    return Settings(tenant_sources=folder_roots(root))


def run_in_order(repo: JobRepository, jobs, store, settings: Settings | None = None) -> list[JobState]:
    """Run each stage job as the queue would hand them out, one after the other."""
    return [run_job(j.id, settings or Settings(), repo, store, lambda j: None) for j in jobs if j.kind == "stage"]


def small_episode(src, dest: Path, n: int = 4) -> Path:
    """A few frames of the synthetic episode, no manifest (each image its own shot), plus a corrupt file."""
    (dest / "images").mkdir(parents=True)
    for p in sorted((src.root / "images").glob("*.png"))[:n]:
        shutil.copy(p, dest / "images" / p.name)
    (dest / "images" / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    return dest


def test_bad_input_fails_the_job_and_the_pipeline_with_a_typed_error(repo, tmp_path):
    (tmp_path / "ep").mkdir()
    (tmp_path / "ep" / "notes.txt").write_text("no media here")
    episode, (pipeline, ingest, sfm) = submit(repo, tmp_path / "ep")
    enqueued = []
    state = run_job(ingest.id, folder_settings(tmp_path), repo, LocalStore(tmp_path / "store"), enqueued.append)
    assert state == JobState.FAILED
    job = repo.get_job(ingest.id)
    assert job.error.code == ErrorCode.UNSUPPORTED_TYPE and "notes.txt" in job.error.message
    assert repo.get_job(pipeline.id).state == JobState.FAILED and enqueued == []
    assert repo.get_job(sfm.id).state == JobState.CANCELLED


def test_the_sfm_stage_reads_its_frames_from_the_store_not_the_folder(repo, tmp_path, synthetic_episode):
    folder = small_episode(synthetic_episode, tmp_path / "ep")
    episode, (pipeline, ingest, sfm) = submit(repo, folder)
    enqueued = []
    store = LocalStore(tmp_path / "store")
    assert run_job(sfm.id, Settings(), repo, store, enqueued.append) == JobState.FAILED  # ingest has not run
    error = repo.get_job(sfm.id).error
    assert error.code == ErrorCode.MISSING_ARTIFACT and "frames.json" in error.message


def test_stored_options_are_validated_again_by_the_worker(repo, tmp_path, synthetic_episode):
    folder = small_episode(synthetic_episode, tmp_path / "ep")
    episode, jobs = new_episode_records("acme", EpisodeSource(kind="folder", location=str(folder)), [Stage.INGEST],
                                        PipelineOptions())
    episode.options = {"ingest": {"sample_fpz": 2}}  # written by something other than the API
    repo.create_episode(episode, jobs)
    assert run_job(jobs[1].id, Settings(), repo, LocalStore(tmp_path / "store"), lambda j: None) == JobState.FAILED
    error = repo.get_job(jobs[1].id).error
    assert error.code == ErrorCode.INVALID_INPUT and "options.ingest.sample_fpz" in error.message


def test_corrupt_files_become_warnings_and_known_cameras_skip_sfm(repo, tmp_path, synthetic_episode):
    folder = small_episode(synthetic_episode, tmp_path / "ep")
    episode, jobs = submit(repo, folder)
    pipeline, ingest, sfm = jobs
    store = LocalStore(tmp_path / "store")
    PrefixedStore(store, episode.artifact_prefix()).put_json(keys.KNOWN_CAMERAS, synthetic_episode.cameras)
    assert run_in_order(repo, jobs, store, folder_settings(tmp_path)) == [JobState.SUCCEEDED, JobState.SUCCEEDED]
    assert any("broken.png" in w for w in repo.get_job(ingest.id).warnings)
    assert keys.FRAMES_INDEX in repo.get_job(ingest.id).artifacts
    job = repo.get_job(sfm.id)
    assert keys.CAMERAS in job.artifacts and job.progress == 1.0
    assert not any(k.startswith("sfm/model") for k in job.artifacts)
    cams = PrefixedStore(store, episode.artifact_prefix()).get_model(keys.CAMERAS, CamerasFile)
    assert len(cams.registered()) == 4
    assert repo.get_job(pipeline.id).state == JobState.SUCCEEDED


class FlakyStore(LocalStore):
    """A store whose writes fail as if the network were down."""

    def put_bytes(self, key: str, data: bytes) -> None:
        raise TransientError("store unreachable")

    def put_file(self, key: str, path: Path) -> None:
        raise TransientError("store unreachable")


def test_transient_errors_are_re_raised_for_retry_and_leave_the_job_open(repo, tmp_path, synthetic_episode):
    folder = small_episode(synthetic_episode, tmp_path / "ep")
    episode, (pipeline, ingest, sfm) = submit(repo, folder)
    with pytest.raises(TransientError):
        run_job(ingest.id, folder_settings(tmp_path), repo, FlakyStore(tmp_path / "store"), lambda j: None)
    job = repo.get_job(ingest.id)
    assert job.state == JobState.RUNNING and "retrying" in job.message
    # the retry (a later delivery of the same task) runs it through
    assert run_job(ingest.id, folder_settings(tmp_path), repo, LocalStore(tmp_path / "store"), lambda j: None) == JobState.SUCCEEDED
    assert repo.get_job(ingest.id).attempts == 2


def test_stage_writes_through_the_s3_backend(repo, tmp_path, s3_store, synthetic_episode):
    folder = small_episode(synthetic_episode, tmp_path / "ep")
    episode, jobs = submit(repo, folder)
    PrefixedStore(s3_store, episode.artifact_prefix()).put_json(keys.KNOWN_CAMERAS, synthetic_episode.cameras)
    assert run_in_order(repo, jobs, s3_store, folder_settings(tmp_path)) == [JobState.SUCCEEDED, JobState.SUCCEEDED]
    listed = {i.key for i in PrefixedStore(s3_store, episode.artifact_prefix()).list("")}
    assert {keys.CAMERAS, keys.FRAMES_INDEX} <= listed and "frames/images/broken.png" not in listed
    assert any(k.startswith(keys.MASKS_PREFIX) for k in listed)


def test_s3_episode_source_is_downloaded_for_the_stage(repo, tmp_path, s3_store, s3_endpoint, synthetic_episode):
    folder = small_episode(synthetic_episode, tmp_path / "ep")
    s3_store.put_tree("episodes/ep1", folder)
    url = f"s3://{s3_store.bucket}/{s3_store.prefix}/episodes/ep1"
    episode, jobs = new_episode_records("acme", EpisodeSource(kind="s3", location=url), [Stage.INGEST],
                                        PipelineOptions())
    repo.create_episode(episode, jobs)
    store = LocalStore(tmp_path / "store")
    settings = Settings(s3_endpoint_url=s3_endpoint,
                        tenant_sources={"acme": TenantSources(s3=[f"s3://{s3_store.bucket}/{s3_store.prefix}/"])})
    assert run_job(jobs[1].id, settings, repo, store, lambda j: None) == JobState.SUCCEEDED
    index = PrefixedStore(store, episode.artifact_prefix()).get_json(keys.FRAMES_INDEX)
    assert len(index["frames"]) == 4


def test_celery_is_configured_for_long_idempotent_jobs():
    settings = Settings()
    conf = make_celery(settings).conf
    assert conf.task_serializer == "json" and conf.accept_content == ["json"]
    assert conf.task_acks_late and conf.worker_prefetch_multiplier == 1 and conf.task_reject_on_worker_lost
    # a dead worker's task comes back within minutes, not after the stage's time limit; a running task renews its
    # claim (and its lease) four times per visibility timeout
    opts = conf.broker_transport_options
    assert opts["visibility_timeout"] <= 300 < conf.task_time_limit
    assert 4 * settings.heartbeat_interval_s() <= min(opts["visibility_timeout"], settings.lease_ttl_s)
    assert opts["unacked_restore_interval"] < opts["visibility_timeout"] and opts["unacked_restore_throttle"] == 1
    assert {r["queue"] for r in conf.task_routes.values()} == {"ingest", "sfm", "nerf", "humans", "analytics"}


def test_stages_working_from_the_store_do_not_fetch_the_episode_media(repo, tmp_path):
    """A NeRF job of an S3 episode never touches the S3 source: it reads the SfM artifacts from the store."""
    source = EpisodeSource(kind="s3", location="s3://no-such-bucket-anywhere/episode")
    episode, jobs = new_episode_records("acme", source, [Stage.NERF], PipelineOptions())
    repo.create_episode(episode, jobs)
    settings = Settings(s3_endpoint_url="http://127.0.0.1:1",  # nothing listens: any S3 call would fail
                        tenant_sources={"acme": TenantSources(s3=["s3://no-such-bucket-anywhere/"])})
    assert run_job(jobs[1].id, settings, repo, LocalStore(tmp_path / "store"), lambda j: None) == JobState.FAILED
    error = repo.get_job(jobs[1].id).error
    assert error.code == ErrorCode.MISSING_ARTIFACT and "cameras.json" in error.message
