"""Bad input and a lost Redis never give a 500: each answer is a 4xx/503 in the documented error shape,
and the spec lists it. The real Redis (db 13) holds the records; no worker consumes the queue here."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import redis
from fastapi.testclient import TestClient

from services.api.main import create_app
from services.api.openapi import spec_document
from shared.config import Settings
from tests.conftest import folder_roots, free_port, redis_db_url
from tests.api.test_api import jpeg_bytes, make_folder, post_folder

API_REDIS = redis_db_url(11)
ACME = {"X-API-Key": "key-acme"}
BEYOND_64_BIT = str(2**64 + 1)
RENDER = {"width": 8, "height": 8, "fx": 8.0, "fy": 8.0, "cx": 4.0, "cy": 4.0,
          "camtoworld": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    redis.Redis.from_url(API_REDIS).flushdb()
    (tmp_path / "episodes").mkdir()
    return Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                    tenant_sources=folder_roots(tmp_path / "episodes"),
                    api_keys="key-acme:acme", max_upload_file_bytes=200_000, max_upload_bytes=400_000)


@pytest.fixture
def client(settings) -> TestClient:
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        yield c
    redis.Redis.from_url(API_REDIS).flushdb()


def error_of(r, status: int) -> dict:
    """The documented error body of a response that must have `status`."""
    assert r.status_code == status, (r.status_code, r.text[:500])
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    return body["error"]


def upload(client, name: str):
    return client.post("/v1/episodes", files=[("files", (name, jpeg_bytes(), "image/jpeg"))], headers=ACME)


# --- paths and names ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["a" * 300 + ".jpg", "x/" + "b" * 300 + "/c.jpg"])
def test_an_upload_name_too_long_for_the_file_system_is_refused(client, settings, name):
    err = error_of(upload(client, name), 422)
    assert err["code"] == "invalid_input" and "too long" in err["message"]
    assert not list(Path(settings.store_root).rglob("*.jpg")), "nothing of the refused upload is stored"


def test_an_upload_name_with_a_nul_byte_is_refused(client):
    # httpx would percent-encode the NUL: write the part by hand
    body = (b'--zzz\r\nContent-Disposition: form-data; name="files"; filename="a\0b.jpg"\r\n'
            b"Content-Type: image/jpeg\r\n\r\n" + jpeg_bytes() + b"\r\n--zzz--\r\n")
    r = client.post("/v1/episodes", content=body,
                    headers={**ACME, "Content-Type": "multipart/form-data; boundary=zzz"})
    assert error_of(r, 422)["code"] == "invalid_input"


@pytest.mark.parametrize("path", [
    "{root}/" + "d" * 300,  # one component over NAME_MAX
    "{root}/" + "/".join(["e" * 200] * 30),  # 6 KB: over PATH_MAX
    "{root}/" + "f" * 100_000,  # 100 KB
    "{root}/ep\0/x",  # a NUL byte
])
def test_a_folder_path_the_file_system_cannot_hold_is_refused(client, tmp_path, path):
    make_folder(tmp_path)  # the allowed root holds a real episode too
    r = post_folder(client, path.format(root=tmp_path / "episodes"))
    err = error_of(r, 422)
    assert err["code"] == "invalid_input", err


def test_a_long_but_valid_folder_name_still_works(client, tmp_path):
    folder = make_folder(tmp_path, name="g" * 250)
    assert post_folder(client, folder).status_code == 202


# --- pagination --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("query", [f"offset={BEYOND_64_BIT}", f"limit={BEYOND_64_BIT}", "offset=-1", "limit=0",
                                   "limit=501", "offset=abc"])
def test_pagination_out_of_bounds_is_refused(client, tmp_path, query):
    ep = post_folder(client, make_folder(tmp_path)).json()["episode_id"]
    for url in (f"/v1/episodes?{query}", f"/v1/jobs?episode={ep}&{query}"):
        err = error_of(client.get(url, headers=ACME), 422)
        assert err["code"] == "invalid_input", (url, err)


def test_pagination_in_bounds_pages(client, tmp_path):
    for i in range(3):
        post_folder(client, make_folder(tmp_path, name=f"ep{i}"))
    page = client.get("/v1/episodes?offset=1&limit=500", headers=ACME).json()
    assert page["total"] == 3 and len(page["items"]) == 2 and page["offset"] == 1 and page["limit"] == 500
    far = client.get(f"/v1/episodes?offset={10**9}", headers=ACME)
    assert far.status_code == 200 and far.json()["items"] == []


# --- Redis down ---------------------------------------------------------------------------------------------


def test_every_endpoint_answers_503_with_retry_after_while_redis_is_down(settings, tmp_path):
    down = settings.model_copy(update={"redis_url": f"redis://127.0.0.1:{free_port()}/0"})
    folder = make_folder(tmp_path)
    calls = [
        ("GET", "/v1/episodes", {}), ("GET", "/v1/episodes/ep_x", {}), ("GET", "/v1/episodes/ep_x/cameras", {}),
        ("POST", "/v1/episodes", {"json": {"source": {"kind": "folder", "path": str(folder)}}}),
        ("POST", "/v1/episodes", {"files": [("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))]}),
        ("GET", "/v1/jobs?episode=ep_x", {}), ("GET", "/v1/jobs/job_x", {}), ("POST", "/v1/jobs/job_x/cancel", {}),
        ("GET", "/v1/jobs/job_x/artifacts", {}), ("GET", "/v1/jobs/job_x/artifacts/cameras.json", {}),
        ("GET", "/v1/episodes/ep_x/people", {}), ("GET", "/v1/episodes/ep_x/frames/a.jpg/humans", {}),
        ("GET", "/v1/episodes/ep_x/scene", {}), ("POST", "/v1/episodes/ep_x/render", {"json": RENDER}),
        ("GET", "/v1/episodes/ep_x/frames/a.jpg/gaze", {}), ("GET", "/v1/episodes/ep_x/analytics", {}),
    ]
    spec = spec_document()
    with TestClient(create_app(down), raise_server_exceptions=False) as c:
        for method, url, kw in calls:
            r = c.request(method, url, headers=ACME, **kw)
            err = error_of(r, 503)
            assert err["code"] == "transient" and int(r.headers["Retry-After"]) > 0, (method, url)
    for path, ops in spec["paths"].items():
        if path.startswith("/v1/"):
            for method, op in ops.items():
                assert "503" in op["responses"], (method, path)
                assert "Retry-After" in op["responses"]["503"].get("headers", {}), (method, path)


# --- request bodies ----------------------------------------------------------------------------------------


def test_a_json_body_over_the_cap_is_refused_while_it_is_read(settings, tmp_path):
    small = settings.model_copy(update={"max_json_body_bytes": 50_000})
    folder = make_folder(tmp_path)
    body = json.dumps({"source": {"kind": "folder", "path": str(folder)}, "options": {"x": "y" * 60_000}}).encode()
    with TestClient(create_app(small), raise_server_exceptions=False) as c:
        headers = {**ACME, "Content-Type": "application/json"}
        declared = c.post("/v1/episodes", content=body, headers=headers)
        chunked = c.post("/v1/episodes", content=iter([body[i:i + 8192] for i in range(0, len(body), 8192)]),
                         headers=headers)  # no Content-Length: counted while read
        render = c.post("/v1/episodes/ep_x/render", content=iter([body]), headers=headers)
        listed = c.get("/v1/episodes", headers=ACME).json()
        fits = c.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}}, headers=ACME)
    assert "content-length" not in {k.lower() for k in chunked.request.headers}
    for r in (declared, chunked, render):
        err = error_of(r, 413)
        assert err["code"] == "file_too_large" and "50000" in err["message"]
    assert listed["total"] == 0, "nothing of a refused body is stored"
    assert fits.status_code == 202


@pytest.mark.parametrize("content_type", [None, "Application/JSON", "text/plain"])
def test_a_body_over_the_cap_is_refused_whatever_its_content_type(settings, tmp_path, content_type):
    small = settings.model_copy(update={"max_json_body_bytes": 50_000})
    body = json.dumps({"source": {"kind": "folder", "path": str(make_folder(tmp_path))}, "x": "y" * 60_000}).encode()
    headers = {**ACME, **({"Content-Type": content_type} if content_type else {})}
    with TestClient(create_app(small), raise_server_exceptions=False) as c:
        declared = c.post("/v1/episodes", content=body, headers=headers)
        chunked = c.post("/v1/episodes/ep_x/render", content=iter([body]), headers=headers)  # a route reading it
    assert content_type is not None or "content-type" not in {k.lower() for k in declared.request.headers}
    for r in (declared, chunked):
        err = error_of(r, 413)
        assert err["code"] == "file_too_large" and "50000" in err["message"]


def test_unknown_keys_in_request_bodies_are_refused_naming_the_key(client, tmp_path):
    folder = make_folder(tmp_path)
    bodies = {"stagez": {"source": {"kind": "folder", "path": str(folder)}, "stagez": ["sfm"]},
              "source.folder.paht": {"source": {"kind": "folder", "path": str(folder), "paht": "x"}},
              "source.s3.bukcet": {"source": {"kind": "s3", "url": "s3://b/p", "bukcet": "x"}}}
    for key, body in bodies.items():
        err = error_of(client.post("/v1/episodes", json=body, headers=ACME), 422)
        assert err["code"] == "invalid_input" and f"{key}: Extra inputs are not permitted" in err["message"], err
    err = error_of(client.post("/v1/episodes/ep_x/render", json={**RENDER, "stagez": 1}, headers=ACME), 422)
    assert "body.stagez: Extra inputs are not permitted" in err["message"], err
    assert client.get("/v1/episodes", headers=ACME).json()["total"] == 0


def test_a_wrong_value_names_its_key_without_echoing_the_whole_body(client):
    body = {**RENDER, "width": "wide", "camtoworld": [["s" * 200] * 4] * 4}
    err = error_of(client.post("/v1/episodes/ep_x/render", json=body, headers=ACME), 422)
    assert "body.width: Input should be a valid integer" in err["message"], err
    assert "s" * 200 not in err["message"], err


# --- the documented error shape everywhere ------------------------------------------------------------------


def test_unknown_routes_and_methods_answer_in_the_error_shape(client):
    assert error_of(client.get("/v1/nothing-here", headers=ACME), 404)["code"] == "not_found"
    assert error_of(client.get("/", headers=ACME), 404)["code"] == "not_found"
    assert error_of(client.delete("/v1/episodes", headers=ACME), 405)["code"] == "invalid_input"


def test_body_parse_errors_answer_in_the_error_shape(client):
    headers = {**ACME, "Content-Type": "application/json"}
    assert error_of(client.post("/v1/episodes", content=b"{not json", headers=headers), 422)["code"] == "invalid_input"
    assert error_of(client.post("/v1/episodes", content=b"[]", headers=headers), 422)["code"] == "invalid_input"
    broken = {**ACME, "Content-Type": "multipart/form-data; boundary=zzz"}
    err = error_of(client.post("/v1/episodes", content=b"--zzz\r\nnot a part", headers=broken), 422)
    assert err["code"] == "invalid_input"
    for body in (b"{", b"\x0e\xff\xfe\t"):  # bad JSON, and not UTF-8 at all (FastAPI's own 400)
        err = error_of(client.post("/v1/episodes/ep_x/render", content=body, headers=headers), 422)
        assert err["code"] == "invalid_input"


def test_the_spec_lists_the_error_answers():
    spec = spec_document()
    ops = spec["paths"]
    schemas = spec["components"]["schemas"]
    refs = set(re.findall(r'"#/components/schemas/([^"]+)"', json.dumps(spec)))
    assert refs <= set(schemas), refs - set(schemas)  # no reference dangles (EpisodeCreate did)
    assert "EpisodeCreate" in refs
    for path in ("/v1/episodes", "/v1/jobs"):
        params = {p["name"]: p["schema"] for p in ops[path]["get"]["parameters"]}
        assert params["offset"]["minimum"] == 0 and params["offset"]["maximum"] < 2**63
        assert params["limit"]["minimum"] == 1 and params["limit"]["maximum"] == 500
    error_schema = json.dumps(spec["components"]["schemas"]["ErrorResponse"])
    assert "ErrorBody" in error_schema
