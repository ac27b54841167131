"""Shared fixtures. Tests talk to the real Redis on 127.0.0.1:6379 (cleaned dbs, see `redis_db_url`) and real worker
processes. scripts/test.sh runs the suite on two pytest-xdist workers, each test file on one of them."""

from __future__ import annotations

import os
import socket
import uuid
from pathlib import Path

import pytest
import redis

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


def folder_roots(root: Path, *tenants: str) -> dict:
    """`Settings.tenant_sources` giving each tenant (default acme) the server folders under `root`, for tests whose
    folder sources are not about authorisation (a tenant without roots reads only `<allowed root>/<tenant>`)."""
    from shared.config import TenantSources

    return {t: TenantSources(folder=[root]) for t in tenants or ("acme",)}


def xdist_worker() -> int:
    """This process's pytest-xdist worker number (0 without xdist)."""
    return int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)


def redis_db_url(db: int) -> str:
    """Redis db `db` (8-15) of the shared server for the first (or only) pytest process, db - 8 for the second:
    test files that flush their db never share it with a file running beside them."""
    if not 8 <= db <= 15:
        raise ValueError(f"test Redis dbs are 8-15, got {db}")
    worker = xdist_worker()
    if worker > 1:
        raise RuntimeError("the test suite's Redis dbs are split for two pytest-xdist workers at most (-n 2)")
    return f"redis://127.0.0.1:6379/{db - 8 * worker}"


TEST_REDIS_URL = os.environ.get("SITCOMS3D_TEST_REDIS_URL") or redis_db_url(15)


def shared_data(*parts: str) -> Path:
    """A data set from ../shared/data, or skip the test saying what is missing."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is not present (reference data lives in ../shared/data beside the repository)")
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def redis_client() -> redis.Redis:
    client = redis.Redis.from_url(TEST_REDIS_URL)
    try:
        client.ping()
    except redis.ConnectionError as exc:  # a hard failure: the suite needs the real Redis
        raise RuntimeError(f"Redis is not reachable at {TEST_REDIS_URL}; .ci/run starts it") from exc
    client.flushdb()
    yield client
    client.flushdb()


@pytest.fixture
def namespace(redis_client) -> str:
    ns = f"t{uuid.uuid4().hex[:8]}"
    yield ns
    for key in redis_client.scan_iter(f"{ns}:*"):
        redis_client.delete(key)


@pytest.fixture(scope="session")
def synthetic_episode(tmp_path_factory):
    """One small synthetic episode with ground truth, shared by the tests that only read it."""
    from shared.synthetic import SyntheticEpisodeConfig, generate_episode

    return generate_episode(tmp_path_factory.mktemp("synthetic") / "episode", SyntheticEpisodeConfig(seed=3))


@pytest.fixture(scope="session")
def s3_endpoint():
    from moto.server import ThreadedMotoServer

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port)
    server.start()
    yield f"http://127.0.0.1:{port}"
    server.stop()


@pytest.fixture
def s3_store(s3_endpoint, monkeypatch):
    import boto3

    from shared.store.s3 import S3Store

    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    bucket = f"bucket-{uuid.uuid4().hex[:12]}"
    boto3.client("s3", endpoint_url=s3_endpoint, region_name="us-east-1").create_bucket(Bucket=bucket)
    return S3Store(bucket, prefix="root", endpoint_url=s3_endpoint)
