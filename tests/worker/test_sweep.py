"""The sweep of crash left-overs: dead jobs' scratch, stale upload staging, store files of unrecorded episodes."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from services.api.services.episodes import new_episode_records
from services.pipeline.options import PipelineOptions
from services.pipeline.registry import plan_stages
from services.worker.runner import job_scratch
from services.worker.sweep import sweep
from shared.config import Settings
from shared.contracts.jobs import EpisodeSource, Stage
from shared.jobs.repository import JobRepository
from shared.store.local import LocalStore
from tests.conftest import TEST_REDIS_URL

HOUR = 3600.0


@pytest.fixture
def repo(redis_client, namespace) -> JobRepository:
    return JobRepository.from_url(TEST_REDIS_URL, namespace)


def age(path: Path, seconds: float) -> None:
    """Make `path` and everything under it look last written `seconds` ago."""
    then = time.time() - seconds
    for root, dirs, files in os.walk(path):
        for name in [*dirs, *files]:
            os.utime(Path(root) / name, (then, then))
    os.utime(path, (then, then))


def test_the_sweep_removes_only_what_no_live_process_owns(repo, tmp_path):
    settings = Settings(work_dir=tmp_path / "work", store_root=tmp_path / "store", lease_ttl_s=30, sweep_grace_s=HOUR)
    settings.work_dir.mkdir()
    store = LocalStore(settings.store_root)

    # a killed worker's scratch (lease lapsed) and a live one's (its owner holds the lease)
    dead = job_scratch(settings, "job_dead0000", "host:1:aa")
    (Path(dead.name) / "work").mkdir()
    (Path(dead.name) / "work" / "database.db").write_bytes(b"x" * 1000)
    live = job_scratch(settings, "job_live0000", "host:2:bb")
    assert repo.acquire_lease("job_live0000", "host:2:bb", ttl_s=30)
    age(Path(dead.name), 120)
    age(Path(live.name), 120)
    fresh_dead = job_scratch(settings, "job_fresh000", "host:3:cc")  # lease gone, but touched just now: kept

    # upload staging: one left by a killed API an hour ago, one of an upload in progress
    staging = settings.upload_staging_root()
    (staging / "upload-old").mkdir(parents=True)
    (staging / "upload-old" / "000000.part").write_bytes(b"y" * 500)
    age(staging / "upload-old", 2 * HOUR)
    (staging / "upload-now").mkdir()

    # store: an upload of an episode never recorded (old), one just stored, and a recorded episode
    store.put_bytes("tenants/acme/episodes/ep_orphan/input/a.jpg", b"z" * 300)
    store.put_bytes("tenants/acme/episodes/ep_inflight/input/a.jpg", b"z")
    episode, jobs = new_episode_records("acme", EpisodeSource(kind="upload", location=""), plan_stages([Stage.SFM]),
                                        PipelineOptions())
    repo.create_episode(episode, jobs)
    store.put_bytes(f"tenants/acme/episodes/{episode.id}/input/a.jpg", b"k")
    store.put_bytes(f"tenants/globex/episodes/{episode.id}/input/a.jpg", b"k")  # acme's id under another tenant
    (settings.store_root / "tenants" / "acme" / "half.jpg.part").write_bytes(b"p" * 200)
    for key in ("tenants/acme/episodes/ep_orphan", f"tenants/acme/episodes/{episode.id}",
                f"tenants/globex/episodes/{episode.id}", "tenants/acme/half.jpg.part"):
        age(settings.store_root / key, 2 * HOUR)

    report = sweep(settings, repo, store)
    assert report.scratch == [Path(dead.name).name]
    assert report.staging == ["upload-old"]
    assert sorted(report.orphan_episodes) == ["tenants/acme/episodes/ep_orphan/",
                                              f"tenants/globex/episodes/{episode.id}/"]
    assert report.bytes_freed == 1000 + len("host:1:aa") + 500 + 300 + 1 + 200
    assert not Path(dead.name).exists() and Path(live.name).exists() and Path(fresh_dead.name).exists()
    assert (staging / "upload-now").exists()
    assert store.exists(f"tenants/acme/episodes/{episode.id}/input/a.jpg")
    assert store.exists("tenants/acme/episodes/ep_inflight/input/a.jpg")
    assert not (settings.store_root / "tenants" / "acme" / "half.jpg.part").exists()
    assert sweep(settings, repo, store).bytes_freed == 0  # nothing left to take
    live.cleanup()
    fresh_dead.cleanup()
