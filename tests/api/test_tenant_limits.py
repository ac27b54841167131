"""Per-tenant limits: request rate and unfinished pipelines (429 with Retry-After), upload size."""

from __future__ import annotations

from pathlib import Path

import pytest
import redis
from fastapi.testclient import TestClient

from services.api.main import create_app
from shared.config import Settings, TenantLimits
from shared.contracts.jobs import JobState
from shared.jobs.repository import JobRepository
from tests.api.test_api import ACME, API_REDIS, GLOBEX, jpeg_bytes, make_folder, post_folder
from tests.conftest import folder_roots


@pytest.fixture
def limited(tmp_path: Path):
    redis.Redis.from_url(API_REDIS).flushdb()
    (tmp_path / "episodes").mkdir()
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                        tenant_sources=folder_roots(tmp_path / "episodes"),
                        api_keys="key-acme:acme,key-globex:globex",
                        tenant_limits={"acme": TenantLimits(requests_per_minute=8, max_active_pipelines=2,
                                                            max_upload_bytes=10_000)})
    with TestClient(create_app(settings)) as client:
        yield client
    redis.Redis.from_url(API_REDIS).flushdb()


def test_a_tenant_over_its_request_rate_gets_429_with_retry_after_and_others_do_not(limited):
    answers = [limited.get("/v1/episodes", headers=ACME) for _ in range(9)]
    assert [r.status_code for r in answers] == [200] * 8 + [429]
    last = answers[-1]
    assert last.json()["error"]["code"] == "rate_limited" and 1 <= int(last.headers["Retry-After"]) <= 61
    assert limited.get("/v1/episodes", headers=GLOBEX).status_code == 200  # default limits: 1200 a minute


def test_unfinished_pipelines_are_capped_and_a_finished_one_frees_a_place(limited, tmp_path):
    first = post_folder(limited, make_folder(tmp_path, "a"), headers={**ACME, "Idempotency-Key": "k1"})
    post_folder(limited, make_folder(tmp_path, "b"))
    third = post_folder(limited, make_folder(tmp_path, "c"))
    assert first.status_code == 202 and third.status_code == 429, third.text
    assert third.json()["error"]["code"] == "rate_limited" and int(third.headers["Retry-After"]) > 0
    # a repeat of an accepted request is still answered with its episode
    again = post_folder(limited, tmp_path / "episodes" / "a", headers={**ACME, "Idempotency-Key": "k1"})
    assert again.status_code == 202 and not again.json()["created"]
    JobRepository.from_url(API_REDIS).finish(first.json()["pipeline_job_id"], JobState.FAILED, "test")
    assert post_folder(limited, tmp_path / "episodes" / "c").status_code == 202


def test_a_tenant_upload_limit_below_the_service_one_is_enforced(limited):
    small = [("files", ("a.jpg", jpeg_bytes(1), "image/jpeg"))]
    big = [("files", (f"{i}.jpg", jpeg_bytes(i), "image/jpeg")) for i in range(8)]
    assert limited.post("/v1/episodes", files=small, headers=GLOBEX).status_code == 202
    r = limited.post("/v1/episodes", files=big, headers=ACME)
    assert r.status_code == 413 and r.json()["error"]["code"] == "file_too_large", r.text
