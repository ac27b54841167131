"""services.client against a scripted transport: retries, idempotent uploads, typed errors."""

from __future__ import annotations

import httpx
import pytest

from services.client.http import ApiError, ClientConfig, Sitcoms3dClient
from services.pipeline.options import parse_options

CREATED = {"episode_id": "ep1", "pipeline_job_id": "p1", "stage_job_ids": {"ingest": "i1", "sfm": "s1"},
           "created": True}


def scripted(answers):
    """A transport answering each request with the next item: a response or an exception to raise."""
    seen: list[httpx.Request] = []

    def handle(request: httpx.Request) -> httpx.Response:
        request.read()
        seen.append(request)
        answer = answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer

    return httpx.MockTransport(handle), seen


def make_client(transport, waits=None, retries=3):
    return Sitcoms3dClient(ClientConfig(base_url="http://api.test", api_key="k", retries=retries), transport=transport,
                           sleep=(waits.append if waits is not None else lambda s: None))


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "ep" / "images").mkdir(parents=True)
    (tmp_path / "ep" / "images" / "a.jpg").write_bytes(b"a")
    (tmp_path / "ep" / "b.jpg").write_bytes(b"b")
    (tmp_path / "ep" / ".hidden").write_bytes(b"x")
    return tmp_path / "ep"


def test_a_submission_survives_503s_and_a_dropped_connection_with_one_idempotency_key(folder):
    busy = httpx.Response(503, headers={"Retry-After": "3"},
                          json={"error": {"code": "service_unavailable", "message": "Redis down"}})
    transport, seen = scripted([busy, httpx.ConnectError("refused"), httpx.Response(202, json=CREATED)])
    waits: list[float] = []
    with make_client(transport, waits) as client:
        created = client.submit_folder(folder, ["sfm"], parse_options('{"preset": "quick"}'))
    assert created.episode_id == "ep1" and created.stage_job_ids["sfm"] == "s1"
    assert len(seen) == 3 and len({r.headers["Idempotency-Key"] for r in seen}) == 1
    assert waits[0] == 3.0  # Retry-After wins over the shorter back-off
    body = seen[-1].content
    assert b'filename="images/a.jpg"' in body and b'filename="b.jpg"' in body and b".hidden" not in body
    assert b'{"preset": "quick"}' in body and seen[-1].headers["X-API-Key"] == "k"


def test_client_errors_are_typed_and_not_retried(folder):
    transport, seen = scripted([httpx.Response(422, json={"error": {"code": "invalid_input",
                                                                    "message": "options.sfm.x: Extra inputs"}})])
    with make_client(transport) as client, pytest.raises(ApiError) as info:
        client.submit_folder(folder)
    assert (info.value.status, info.value.code) == (422, "invalid_input") and len(seen) == 1


def test_retries_run_out(folder):
    transport, seen = scripted([httpx.Response(503, json={"error": {"code": "service_unavailable", "message": "x"}})] * 3)
    with make_client(transport, retries=2) as client, pytest.raises(ApiError) as info:
        client.job("j1")
    assert info.value.status == 503 and len(seen) == 3


def test_wait_polls_until_terminal():
    def job(state, progress):
        return httpx.Response(200, json={"id": "p1", "episode_id": "ep1", "kind": "pipeline", "state": state,
                                         "progress": progress, "created_at": "2026-12-17T00:00:00Z",
                                         "updated_at": "2026-12-17T00:00:00Z"})
    transport, seen = scripted([job("queued", 0.0), job("running", 0.5), job("succeeded", 1.0)])
    states = []
    with make_client(transport) as client:
        final = client.wait("p1", poll_s=0, on_update=lambda j: states.append(j.state.value))
    assert final.state.value == "succeeded" and states == ["queued", "running", "succeeded"]


def test_an_empty_or_missing_folder_is_refused_before_any_request(tmp_path):
    transport, seen = scripted([])
    with make_client(transport) as client:
        with pytest.raises(FileNotFoundError):
            client.submit_folder(tmp_path / "nope")
        (tmp_path / "empty").mkdir()
        with pytest.raises(FileNotFoundError):
            client.submit_folder(tmp_path / "empty")
    assert seen == []
