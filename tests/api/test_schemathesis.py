"""schemathesis (property-based, from the served spec) against the app: no server error, nothing outside the spec.

Every operation is exercised, the JSON body of POST /v1/episodes included, with the tenant's API key; generated
episode and job ids do not exist, so most answers are documented 4xx: what is checked is that each answer is one
the spec lists, in its documented shape, and that none is a 5xx. Left out: `positive_data_acceptance` (a body the
schema admits may still be refused for what JSON Schema cannot say, e.g. a `camtoworld` that is not a rigid motion).
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import pytest
import redis

schemathesis = pytest.importorskip("schemathesis")  # a dev dependency: pyproject.toml [dev]
from hypothesis import HealthCheck, settings  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

from services.api.main import create_app  # noqa: E402
from shared.config import Settings  # noqa: E402
from tests.api.test_api import API_REDIS  # noqa: E402

ROOT = Path(tempfile.mkdtemp(prefix="sitcoms3d-schemathesis-"))
APP = create_app(Settings(redis_url=API_REDIS, store_root=ROOT / "store", allowed_roots=[ROOT / "episodes"],
                          work_dir=ROOT / "work", api_keys="key-acme:acme"))
SCHEMA = schemathesis.openapi.from_asgi("/openapi.json", APP)


@pytest.fixture(scope="module", autouse=True)
def clean_redis():
    redis.Redis.from_url(API_REDIS).flushdb()
    yield
    redis.Redis.from_url(API_REDIS).flushdb()
    shutil.rmtree(ROOT, ignore_errors=True)


@SCHEMA.parametrize()
@settings(max_examples=8, deadline=None, suppress_health_check=list(HealthCheck))
def test_every_operation_answers_within_its_spec(case):
    case.call_and_validate(headers={"X-API-Key": "key-acme"}, excluded_checks=[positive_data_acceptance])
