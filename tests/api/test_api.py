"""HTTP API against the real Redis (db 14: records and broker queue; no worker consumes here)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from services.api.main import create_app
from services.api.openapi import render, spec_document
from shared.config import Settings, TenantSources
from shared.contracts.jobs import Stage
from shared.jobs.repository import JobRepository
from tests.conftest import REPO_ROOT, folder_roots, redis_db_url

API_REDIS = redis_db_url(14)
ACME = {"X-API-Key": "key-acme"}
GLOBEX = {"X-API-Key": "key-globex"}


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    redis.Redis.from_url(API_REDIS).flushdb()
    (tmp_path / "episodes").mkdir()
    return Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                    tenant_sources=folder_roots(tmp_path / "episodes"),
                    api_keys="key-acme:acme,key-globex:globex", max_upload_file_bytes=200_000,
                    max_upload_bytes=400_000)


@pytest.fixture
def client(settings) -> TestClient:
    with TestClient(create_app(settings)) as c:
        yield c
    redis.Redis.from_url(API_REDIS).flushdb()


def jpeg_bytes(seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def make_folder(root: Path, name: str = "ep1", n: int = 3) -> Path:
    folder = root / "episodes" / name
    folder.mkdir(parents=True)
    for i in range(n):
        (folder / f"{i:03d}.jpg").write_bytes(jpeg_bytes(i))
    return folder


def post_folder(client, path, headers=ACME, **extra):
    return client.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(path)}, **extra},
                       headers=headers)


def queued_task_ids() -> list[str]:
    """Task ids waiting in any stage queue."""
    r = redis.Redis.from_url(API_REDIS)
    return [json.loads(m)["headers"]["id"] for s in Stage for m in r.lrange(s.value, 0, -1)]


def test_auth_required(client, settings, tmp_path):
    folder = make_folder(tmp_path)
    assert post_folder(client, folder, headers={}).status_code == 401
    r = post_folder(client, folder, headers={"X-API-Key": "wrong"})
    assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"


def test_submit_folder_creates_jobs_and_enqueues_the_first_stage(client, tmp_path):
    r = post_folder(client, make_folder(tmp_path))
    assert r.status_code == 202, r.text
    body = r.json()
    assert body["created"] and list(body["stage_job_ids"]) == ["ingest", "sfm"]  # sfm requires ingest
    assert queued_task_ids() == [body["stage_job_ids"]["ingest"]]
    job = client.get(f"/v1/jobs/{body['stage_job_ids']['sfm']}", headers=ACME).json()
    assert job["state"] == "queued" and job["parent_id"] == body["pipeline_job_id"]
    assert "tenant" not in job
    page = client.get("/v1/jobs", params={"episode": body["episode_id"]}, headers=ACME).json()
    assert page["total"] == 3 and {j["kind"] for j in page["items"]} == {"pipeline", "stage"}


def test_idempotency_key_returns_same_ids(client, tmp_path):
    folder = make_folder(tmp_path)
    h = {**ACME, "Idempotency-Key": "req-1"}
    a = post_folder(client, folder, headers=h).json()
    b = post_folder(client, folder, headers=h).json()
    assert a["episode_id"] == b["episode_id"] and a["stage_job_ids"] == b["stage_job_ids"]
    assert a["created"] and not b["created"]
    first = a["stage_job_ids"]["ingest"]
    assert queued_task_ids() == [first, first], "a retry sends the unstarted first stage again, under its own id"


def test_an_idempotency_key_reused_for_another_request_is_a_409(client, tmp_path):
    h = {**ACME, "Idempotency-Key": "req-9"}
    first = post_folder(client, make_folder(tmp_path, "a"), headers=h)
    other_folder = post_folder(client, make_folder(tmp_path, "b"), headers=h)
    other_options = post_folder(client, make_folder(tmp_path, "a2"), headers=h, options={"preset": "quick"})
    assert first.status_code == 202
    for r in (other_folder, other_options):
        assert r.status_code == 409 and r.json()["error"]["code"] == "idempotency_conflict", r.text
    assert post_folder(client, tmp_path / "episodes" / "a", headers=h).json()["episode_id"] == first.json()["episode_id"]


def test_a_duplicate_upload_stores_nothing_and_a_failed_one_frees_its_key(client, settings, tmp_path):
    h = {**ACME, "Idempotency-Key": "up-1"}
    files = [("files", ("a.jpg", jpeg_bytes(1), "image/jpeg")), ("files", ("b.jpg", jpeg_bytes(2), "image/jpeg"))]
    too_big = [("files", ("a.jpg", b"x" * (settings.max_upload_file_bytes + 1), "image/jpeg"))]
    assert client.post("/v1/episodes", files=too_big, headers=h).status_code == 413
    a = client.post("/v1/episodes", files=files, headers=h)
    assert a.status_code == 202, a.text  # the refused upload did not keep the key
    b = client.post("/v1/episodes", files=files, headers=h)
    assert b.status_code == 202 and b.json()["episode_id"] == a.json()["episode_id"] and not b.json()["created"]
    tenant_root = settings.store_root / "tenants" / "acme" / "episodes"
    assert sorted(p.name for p in tenant_root.iterdir()) == [a.json()["episode_id"]]
    changed = [("files", ("a.jpg", jpeg_bytes(1), "image/jpeg")), ("files", ("b.jpg", jpeg_bytes(3), "image/jpeg"))]
    assert client.post("/v1/episodes", files=changed, headers=h).status_code == 409
    assert sorted(p.name for p in tenant_root.iterdir()) == [a.json()["episode_id"]]


def test_an_episode_whose_first_send_the_broker_refuses_is_accepted_and_sent_by_the_reaper(settings, tmp_path):
    """Review finding 6: the records are stored before the send, so a refused send must not answer an error (the
    episode runs anyway; a client retrying without an Idempotency-Key would get two). It is a 202 saying the
    dispatch is pending; the reaper sends the task; nothing is lost and nothing runs twice."""
    import time

    from services.worker.reaper import broker_lookup, resend_lost
    from shared.jobs.queue import enqueue, make_celery

    refusing = settings.model_copy(update={"broker_url": "redis://127.0.0.1:1/0"})  # nothing listens there
    folder = make_folder(tmp_path)
    with TestClient(create_app(refusing)) as down:
        r = post_folder(down, folder)
        assert r.status_code == 202, r.text
        body = r.json()
        assert body["created"] and body["dispatch"] == "pending"
        replay = post_folder(down, folder, headers={**ACME, "Idempotency-Key": "k-1"})  # a keyed one: the same
        assert replay.status_code == 202 and replay.json()["dispatch"] == "pending"
        again = post_folder(down, folder, headers={**ACME, "Idempotency-Key": "k-1"})
        assert again.json()["episode_id"] == replay.json()["episode_id"] and not again.json()["created"]
    assert queued_task_ids() == []
    first = body["stage_job_ids"]["ingest"]
    repo = JobRepository.from_url(API_REDIS)
    assert repo.get_job(first).state == "queued" and first in repo.dispatched_before(time.time())

    sent: list[str] = []
    celery = make_celery(settings)

    def send(job) -> None:
        sent.append(job.id)
        enqueue(celery, job)

    reaper_settings = settings.model_copy(update={"lease_ttl_s": 2})
    missing: dict[str, float] = {}
    time.sleep(2.1)  # sent at least a lease TTL ago
    assert resend_lost(repo, reaper_settings, send, broker_lookup(repo.r), missing).resent == []  # seen missing once
    for job_id in missing:
        missing[job_id] -= reaper_settings.lease_ttl_s  # ... and again a lease TTL later
    report = resend_lost(repo, reaper_settings, send, broker_lookup(repo.r), missing)
    assert first in report.resent and sorted(queued_task_ids()) == sorted(report.resent) == sorted(sent)
    with TestClient(create_app(settings)) as up:  # the broker is back: a repeat of the keyed request sends nothing
        assert post_folder(up, folder, headers={**ACME, "Idempotency-Key": "k-1"}).json()["dispatch"] == "sent"
    assert len(queued_task_ids()) == len(set(sent)) + 1  # the keyed episode's unstarted first stage, once more


def test_other_tenant_sees_nothing(client, tmp_path):
    body = post_folder(client, make_folder(tmp_path)).json()
    assert client.get(f"/v1/jobs/{body['pipeline_job_id']}", headers=GLOBEX).status_code == 404
    assert client.get(f"/v1/episodes/{body['episode_id']}", headers=GLOBEX).status_code == 404
    assert client.get("/v1/jobs", params={"episode": body["episode_id"]}, headers=GLOBEX).status_code == 404
    assert client.post(f"/v1/jobs/{body['pipeline_job_id']}/cancel", headers=GLOBEX).status_code == 404
    assert client.get("/v1/episodes", headers=GLOBEX).json()["total"] == 0


@pytest.mark.parametrize("case,status,code", [
    ("outside", 403, "path_not_allowed"),
    ("symlink_escape", 403, "path_not_allowed"),
    ("missing", 404, "not_found"),
    ("empty", 422, "empty_episode"),
    ("only_text", 422, "unsupported_type"),
])
def test_bad_folders_are_refused_with_typed_errors(client, tmp_path, case, status, code):
    root = tmp_path / "episodes"
    if case == "outside":
        path = tmp_path
    elif case == "symlink_escape":
        (tmp_path / "secret").mkdir()
        (tmp_path / "secret" / "a.jpg").write_bytes(jpeg_bytes())
        path = root / "link"
        path.symlink_to(tmp_path / "secret")
    elif case == "missing":
        path = root / "nope"
    elif case == "empty":
        path = root / "empty"
        path.mkdir()
    else:
        path = root / "txt"
        path.mkdir()
        (path / "notes.txt").write_text("hi")
    r = post_folder(client, path)
    assert r.status_code == status, r.text
    assert r.json()["error"]["code"] == code
    assert queued_task_ids() == []


def test_unknown_stage_is_refused(client, tmp_path):
    r = post_folder(client, make_folder(tmp_path), stages=["sfm", "gaze"])
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_input"
    assert "gaze" in r.json()["error"]["message"]
    files = [("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))]
    r = client.post("/v1/episodes", files=files, data={"stages": "sfm,gaze"}, headers=ACME)
    assert r.status_code == 422 and r.json()["error"]["code"] == "stage_not_available"
    assert queued_task_ids() == []


def test_pipeline_of_all_stages_is_queued_in_order(client, tmp_path):
    body = post_folder(client, make_folder(tmp_path), stages=["humans", "sfm", "nerf"]).json()
    assert list(body["stage_job_ids"]) == ["ingest", "sfm", "nerf", "humans"]
    assert queued_task_ids() == [body["stage_job_ids"]["ingest"]]  # the next ones follow as each succeeds


def test_a_new_episode_runs_the_stages_its_request_needs(client, tmp_path):
    body = post_folder(client, make_folder(tmp_path), stages=["nerf"]).json()
    assert list(body["stage_job_ids"]) == ["ingest", "sfm", "nerf"]
    assert client.get(f"/v1/episodes/{body['episode_id']}", headers=ACME).json()["stages"] == ["ingest", "sfm", "nerf"]


def test_multipart_upload_is_stored_under_the_episode(client, settings):
    files = [("files", ("shot1/a.jpg", jpeg_bytes(1), "image/jpeg")),
             ("files", ("shot1/b.jpg", jpeg_bytes(2), "image/jpeg"))]
    r = client.post("/v1/episodes", files=files, data={"stages": "sfm"}, headers=ACME)
    assert r.status_code == 202, r.text
    ep = r.json()["episode_id"]
    stored = sorted(p.relative_to(settings.store_root).as_posix() for p in settings.store_root.rglob("*.jpg"))
    assert stored == [f"tenants/acme/episodes/{ep}/input/shot1/a.jpg", f"tenants/acme/episodes/{ep}/input/shot1/b.jpg"]
    assert client.get(f"/v1/episodes/{ep}", headers=ACME).json()["source_kind"] == "upload"


@pytest.mark.parametrize("name", ["../evil.jpg", "/etc/x.jpg", "a/../../b.jpg"])
def test_upload_names_cannot_escape(client, name):
    r = client.post("/v1/episodes", files=[("files", (name, jpeg_bytes(), "image/jpeg"))], headers=ACME)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_input"


def test_upload_too_large_is_refused_and_nothing_is_kept(client, settings):
    big = io.BytesIO(b"\0" * 300_000)
    r = client.post("/v1/episodes", files=[("files", ("a.mp4", big, "video/mp4"))], headers=ACME)
    assert r.status_code == 413 and r.json()["error"]["code"] == "file_too_large"
    assert not list(settings.store_root.rglob("*.mp4"))
    assert queued_task_ids() == []


def test_cancel_a_queued_pipeline(client, tmp_path):
    body = post_folder(client, make_folder(tmp_path)).json()
    r = client.post(f"/v1/jobs/{body['pipeline_job_id']}/cancel", headers=ACME)
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert client.get(f"/v1/jobs/{body['stage_job_ids']['sfm']}", headers=ACME).json()["state"] == "cancelled"


def test_cameras_not_ready_is_a_conflict(client, tmp_path):
    body = post_folder(client, make_folder(tmp_path)).json()
    r = client.get(f"/v1/episodes/{body['episode_id']}/cameras", headers=ACME)
    assert r.status_code == 409 and "queued" in r.json()["error"]["message"]


def test_healthz(client, settings):
    r = client.get("/healthz")
    assert r.status_code == 200 and r.json() == {"status": "ok", "redis": "ok", "store": "ok"}
    down = settings.model_copy(update={"redis_url": "redis://127.0.0.1:1/0"})
    with TestClient(create_app(down)) as c:
        r = c.get("/healthz")
    assert r.status_code == 503 and r.json()["redis"].startswith("error")


def test_committed_openapi_matches_the_served_one():
    committed = (REPO_ROOT / "api-spec" / "openapi.json").read_text()
    assert committed == render(spec_document()), "api-spec/openapi.json is stale: run `sitcoms3d openapi`"


def test_s3_sources_are_checked_before_queueing(settings, s3_store, s3_endpoint):
    s3_store.put_bytes("episodes/ep1/a.jpg", jpeg_bytes())
    app_settings = settings.model_copy(update={"s3_endpoint_url": s3_endpoint, "tenant_sources": {
        "acme": TenantSources(s3=[f"s3://{s3_store.bucket}/root/episodes/"])}})
    with TestClient(create_app(app_settings)) as c:
        ok = c.post("/v1/episodes", json={"source": {"kind": "s3",
                    "url": f"s3://{s3_store.bucket}/root/episodes/ep1"}}, headers=ACME)
        empty = c.post("/v1/episodes", json={"source": {"kind": "s3",
                       "url": f"s3://{s3_store.bucket}/root/episodes/none"}}, headers=ACME)
        bad = c.post("/v1/episodes", json={"source": {"kind": "s3", "url": "http://x/y"}}, headers=ACME)
    assert ok.status_code == 202, ok.text
    assert empty.status_code == 422 and empty.json()["error"]["code"] == "empty_episode"
    assert bad.status_code == 422 and bad.json()["error"]["code"] == "invalid_input"
    assert len(queued_task_ids()) == 1


def test_declared_upload_size_is_checked_first(client):
    big = io.BytesIO(b"\0" * 500_000)
    r = client.post("/v1/episodes", files=[("files", ("a.mp4", big, "video/mp4"))], headers=ACME)
    assert r.status_code == 413 and "exceeds 400000" in r.json()["error"]["message"]


def stored_options(episode_id: str) -> dict:
    return JobRepository.from_url(API_REDIS).get_episode(episode_id, "acme").options


def test_the_request_s_ingest_options_decide_which_files_are_media(client, tmp_path):
    folder = tmp_path / "episodes" / "webp"
    folder.mkdir(parents=True)
    (folder / "a.webp").write_bytes(jpeg_bytes())
    refused = post_folder(client, folder)
    assert refused.status_code == 422 and refused.json()["error"]["code"] == "unsupported_type"
    accepted = post_folder(client, folder, options={"ingest": {"image_extensions": ["webp"]}})
    assert accepted.status_code == 202, accepted.text
    jpgs = post_folder(client, make_folder(tmp_path, "jpgs"), options={"ingest": {"image_extensions": ["webp"]}})
    assert jpgs.status_code == 422 and jpgs.json()["error"]["code"] == "unsupported_type"


@pytest.mark.parametrize("options,key", [
    ({"ingest": {"sample_fpz": 1}}, "options.ingest.sample_fpz"),
    ({"ingest": {"sample_fps": -1}}, "options.ingest.sample_fps"),
    ({"sfm": {"sfm": {"max_image_size": 1200}}}, "options.sfm.sfm"),  # the old nested shape
    ({"sfm": {"max_image_size": "big"}}, "options.sfm.max_image_size"),
    ({"nerf": {"trainer": {"max_stepz": 10}}}, "options.nerf.trainer.max_stepz"),
    ({"nerf": {"grid_resolution": 1}}, "options.nerf.grid_resolution"),
    ({"humans": {"keypoints": "guess"}}, "options.humans.keypoints"),
    ({"gaze": {}}, "options.gaze"),
    ({"preset": "fastest"}, "options.preset"),
])
def test_a_wrong_option_is_refused_at_submit_naming_its_key(client, tmp_path, options, key):
    r = post_folder(client, make_folder(tmp_path), stages=["humans", "nerf"], options=options)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_input"
    assert key in r.json()["error"]["message"]
    files = [("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))]
    r = client.post("/v1/episodes", files=files, data={"stages": "nerf", "options": json.dumps(options)}, headers=ACME)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_input"
    assert key in r.json()["error"]["message"]
    assert queued_task_ids() == []


@pytest.mark.parametrize("key", ["anny_cache_dir", "smpl_model_path"])
def test_server_paths_in_the_options_are_refused_at_submit(client, tmp_path, key):
    options = {"humans": {"body_model": "smpl", key: "/etc/passwd"}}
    r = post_folder(client, make_folder(tmp_path), stages=["humans"], options=options)
    assert r.status_code == 422 and r.json()["error"]["code"] == "invalid_input"
    assert f"options.humans.{key} is set by the server operator" in r.json()["error"]["message"]
    files = [("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))]
    r = client.post("/v1/episodes", files=files, data={"stages": "humans", "options": json.dumps(options)},
                    headers=ACME)
    assert r.status_code == 422 and f"options.humans.{key} is set by the server operator" in r.json()["error"]["message"]
    assert queued_task_ids() == [] and client.get("/v1/episodes", headers=ACME).json()["total"] == 0


def test_an_unknown_humans_option_is_refused(client, tmp_path):
    r = post_folder(client, make_folder(tmp_path), stages=["humans"], options={"humans": {"keypoint": "detect"}})
    assert r.status_code == 422 and "options.humans.keypoint" in r.json()["error"]["message"]


def test_options_are_stored_as_the_user_set_them(client, tmp_path):
    options = {"preset": "quick", "sfm": {"max_image_size": 1200}, "nerf": {"trainer": {"max_steps": 50}}}
    body = post_folder(client, make_folder(tmp_path), stages=["nerf"], options=options).json()
    assert stored_options(body["episode_id"]) == options  # not the defaults: the preset still applies later
    files = [("files", ("a.jpg", jpeg_bytes(), "image/jpeg"))]
    r = client.post("/v1/episodes", files=files, data={"options": json.dumps({"sfm": {"use_masks": False}})},
                    headers=ACME)
    assert r.status_code == 202, r.text
    assert stored_options(r.json()["episode_id"]) == {"sfm": {"use_masks": False}}


def test_the_spec_lists_every_stage_option():
    schemas = spec_document()["components"]["schemas"]
    options = schemas["PipelineOptions"]
    assert options["additionalProperties"] is False
    assert set(options["properties"]) == {"preset"} | {s.value for s in Stage}
    assert schemas["SfmConfig"]["properties"]["max_image_size"]["default"] == 1600
    assert schemas["EpisodeCreate"]["properties"]["options"]["$ref"] == "#/components/schemas/PipelineOptions"

