"""Webhooks: a finished pipeline's notification joins the outbox atomically and is sent signed, retried with
back-off, to a real HTTP receiver."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import pytest
from fastapi.testclient import TestClient

from services.api.main import create_app
from services.worker.webhooks import deliver_due, signature
from shared.config import Settings
from shared.contracts.jobs import JobState
from shared.jobs.repository import JobRepository
from tests.api.test_api import ACME, API_REDIS, make_folder, post_folder
from tests.conftest import folder_roots

SECRET = "s3cr3t"


class Receiver:
    """A loopback HTTP server answering each POST with the next status of `statuses`; keeps what it got."""

    def __init__(self, statuses: list[int]) -> None:
        self.statuses, self.received = list(statuses), []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.received.append((dict(self.headers), body))
                self.send_response(outer.statuses.pop(0))
                self.end_headers()

            def log_message(self, *args) -> None:
                pass

        self.server = HTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()


@pytest.fixture
def api(tmp_path):
    import redis

    redis.Redis.from_url(API_REDIS).flushdb()
    (tmp_path / "episodes").mkdir()
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                        tenant_sources=folder_roots(tmp_path / "episodes", "acme", "globex"),
                        api_keys="key-acme:acme,key-globex:globex", webhook_secrets={"acme": SECRET},
                        webhook_backoff_s=5, webhook_max_attempts=3)
    with TestClient(create_app(settings)) as client:
        yield client, settings
    redis.Redis.from_url(API_REDIS).flushdb()


def test_a_finished_pipeline_is_notified_signed_and_retried_until_accepted(api, tmp_path):
    client, settings = api
    receiver = Receiver([500, 200])
    try:
        body = post_folder(client, make_folder(tmp_path), webhook_url=receiver.url).json()
        repo = JobRepository.from_url(API_REDIS)
        repo.finish(body["stage_job_ids"]["ingest"], JobState.SUCCEEDED)
        assert repo.pending_webhooks() == 0  # a stage's end is not the pipeline's
        repo.finish(body["pipeline_job_id"], JobState.SUCCEEDED)
        assert repo.pending_webhooks() == 1
        t0 = 1e10  # the outbox entry is due now; pretend the clock is far ahead to drive the back-off
        assert deliver_due(repo, settings, now=t0) == 0  # the receiver said 500
        assert deliver_due(repo, settings, now=t0 + 4) == 0 and len(receiver.received) == 1  # not due yet
        assert deliver_due(repo, settings, now=t0 + 6) == 1 and repo.pending_webhooks() == 0
        headers, raw = receiver.received[-1]
        assert headers["X-Sitcoms3d-Signature"] == signature(SECRET, headers["X-Sitcoms3d-Timestamp"], raw)
        sent = json.loads(raw)
        assert sent["event"] == "pipeline.finished" and sent["state"] == "succeeded"
        assert sent["pipeline_job_id"] == body["pipeline_job_id"] and sent["episode_id"] == body["episode_id"]
        assert receiver.received[0][1] == raw  # the retry sent the same notification
    finally:
        receiver.close()


def test_a_receiver_that_keeps_failing_is_given_up_after_the_attempts(api, tmp_path):
    client, settings = api
    receiver = Receiver([503, 503, 503])
    try:
        body = post_folder(client, make_folder(tmp_path), webhook_url=receiver.url).json()
        repo = JobRepository.from_url(API_REDIS)
        repo.finish(body["pipeline_job_id"], JobState.FAILED, "test")
        for now in (1e10, 1e10 + 6, 1e10 + 20):
            deliver_due(repo, settings, now=now)
        assert len(receiver.received) == 3 and repo.pending_webhooks() == 0
        assert repo.stats()["event|webhook_gave_up"] == 1.0
    finally:
        receiver.close()


def test_webhooks_need_a_secret_and_an_http_url(api, tmp_path):
    client, _ = api
    no_secret = post_folder(client, make_folder(tmp_path, "a"), headers={"X-API-Key": "key-globex"},
                            webhook_url="https://example.com/hook")
    assert no_secret.status_code == 422 and "secret" in no_secret.json()["error"]["message"]
    for bad in ("ftp://example.com/x", "https://", "https://example.com/" + "x" * 3000):
        assert post_folder(client, make_folder(tmp_path, f"b{len(bad)}"), webhook_url=bad).status_code == 422
    files = [("files", ("a.jpg", b"\xff\xd8\xff", "image/jpeg"))]
    r = client.post("/v1/episodes", files=files, data={"webhook_url": "gopher://x"}, headers=ACME)
    assert r.status_code == 422 and "webhook_url" in r.json()["error"]["message"]
