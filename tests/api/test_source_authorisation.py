"""Sources are authorised per tenant: at submit time through the HTTP API (403 path_not_allowed) and again in the
worker before any read, over every source kind, against moto's S3 server and the real Redis (db 12)."""

from __future__ import annotations

import uuid
from pathlib import Path

import boto3
import pytest
import redis
from fastapi.testclient import TestClient

from services.api.main import create_app
from services.worker.inputs import materialize_episode
from services.worker.runner import run_job
from shared.config import Settings, TenantSources
from shared.contracts.jobs import JobState
from shared.errors import ErrorCode
from shared.jobs.repository import JobRepository
from shared.store import build_store
from shared.store.base import PrefixedStore
from tests.api.test_api import jpeg_bytes
from tests.conftest import redis_db_url

SOURCES_REDIS = redis_db_url(12)
TA = {"X-API-Key": "key-ta"}
TB = {"X-API-Key": "key-tb"}


class World:
    """Two tenants with their own media buckets and folders, and a service store in a shared S3 bucket."""

    def __init__(self, root: Path, endpoint: str) -> None:
        tag = uuid.uuid4().hex[:10]
        self.svc, self.media_ta, self.media_tb = f"svc-{tag}", f"media-ta-{tag}", f"media-tb-{tag}"
        s3 = boto3.client("s3", endpoint_url=endpoint, region_name="us-east-1")
        for bucket in (self.svc, self.media_ta, self.media_tb):
            s3.create_bucket(Bucket=bucket)
        for bucket, key in [(self.media_ta, "ok/ep1/a.jpg"), (self.media_ta, "okay/ep1/a.jpg"),
                            (self.media_ta, "secret/a.jpg"), (self.media_tb, "ep1/a.jpg"),
                            (self.svc, "other/ep1/a.jpg")]:
            s3.put_object(Bucket=bucket, Key=key, Body=jpeg_bytes())
        self.folders = root / "folders"  # ta and tb list their own folder roots; tc and "../folders/ta" none
        for tenant in ("ta", "tb", "tc"):
            (self.folders / tenant / "ep1").mkdir(parents=True)
            (self.folders / tenant / "ep1" / "a.jpg").write_bytes(jpeg_bytes())
        (self.folders / "tb" / "link").symlink_to(self.folders / "ta" / "ep1")
        (self.folders / "tc" / "link").symlink_to(self.folders / "tb" / "ep1")
        self.store_root = self.folders / "tb" / "store"  # inside tb's folder root: still never a source
        self.work_dir = self.folders / "tb" / "work"  # likewise: it holds materialised episodes of every tenant
        (self.work_dir / "sitcoms3d-job-x" / "episode").mkdir(parents=True)
        (self.work_dir / "sitcoms3d-job-x" / "episode" / "a.jpg").write_bytes(jpeg_bytes())
        # tb's S3 roots name the whole service bucket: its store prefix stays refused whatever the config says
        self.settings = Settings(
            redis_url=SOURCES_REDIS, store_backend="s3", s3_bucket=self.svc, s3_prefix="store",
            s3_endpoint_url=endpoint, store_root=self.store_root, work_dir=self.work_dir,
            api_keys="key-ta:ta,key-tb:tb,key-tc:tc,key-td:../folders/ta",
            allowed_roots=[self.folders],
            tenant_sources={"ta": TenantSources(s3=[f"s3://{self.media_ta}/ok/"], folder=[self.folders / "ta"]),
                            "tb": TenantSources(s3=[f"s3://{self.media_tb}/", f"s3://{self.svc}/"],
                                                folder=[self.folders / "tb"])})
        self.local_settings = self.settings.model_copy(update={"store_backend": "local"})


@pytest.fixture
def world(tmp_path, s3_endpoint, monkeypatch) -> World:
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "test")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "test")
    redis.Redis.from_url(SOURCES_REDIS).flushdb()
    yield World(tmp_path, s3_endpoint)
    redis.Redis.from_url(SOURCES_REDIS).flushdb()


def upload(client: TestClient, headers: dict) -> dict:
    r = client.post("/v1/episodes", files=[("files", ("images/a.jpg", jpeg_bytes(), "image/jpeg"))],
                    data={"stages": "sfm"}, headers=headers)
    assert r.status_code == 202, r.text
    return r.json()


def post_s3(client: TestClient, url: str, headers: dict):
    return client.post("/v1/episodes", json={"source": {"kind": "s3", "url": url}}, headers=headers)


def post_folder(client: TestClient, path: str, headers: dict):
    return client.post("/v1/episodes", json={"source": {"kind": "folder", "path": path}}, headers=headers)


def refused(r) -> bool:
    return r.status_code == 403 and r.json()["error"]["code"] == "path_not_allowed"


def test_s3_sources_matrix(world: World):
    with TestClient(create_app(world.settings)) as c:
        ep_a = upload(c, TA)["episode_id"]
        a_input = f"s3://{world.svc}/store/tenants/ta/episodes/{ep_a}/input"
        assert boto3.client("s3", endpoint_url=world.settings.s3_endpoint_url, region_name="us-east-1").list_objects_v2(
            Bucket=world.svc, Prefix=f"store/tenants/ta/episodes/{ep_a}/input/")["KeyCount"] == 1
        allowed = {
            "own root": (f"s3://{world.media_tb}/ep1", TB),
            "own root, bucket in capitals, trailing slash": (f"s3://{world.media_tb.upper()}/ep1/", TB),
            "own root, doubled slashes": (f"s3://{world.media_ta}//ok//ep1", TA),
            "own root, through '..' that stays inside": (f"s3://{world.media_ta}/ok/x/../ep1", TA),
            "outside the store in a configured service bucket": (f"s3://{world.svc}/other/ep1", TB),
        }
        forbidden = {
            "other tenant's media": (f"s3://{world.media_ta}/ok/ep1", TB),
            "other tenant's upload in the store": (a_input, TB),
            "other tenant's root in the store": (f"s3://{world.svc}/store/tenants/ta", TB),
            "the store's tenants root": (f"s3://{world.svc}/store/tenants", TB),
            "the service's store prefix": (f"s3://{world.svc}/store", TB),
            "the whole service bucket": (f"s3://{world.svc}", TB),
            "the whole service bucket, slash": (f"s3://{world.svc}/", TB),
            "the whole bucket in capitals": (f"s3://{world.svc.upper()}/", TB),
            "own upload in the store": (a_input, TA),
            "a sibling prefix of the root": (f"s3://{world.media_ta}/okay/ep1", TA),
            "'..' out of the root": (f"s3://{world.media_ta}/ok/../secret", TA),
            "'..' into the store": (f"s3://{world.svc}/other/../store/tenants/ta", TB),
            "'..' above the bucket": (f"s3://{world.media_tb}/../{world.media_ta}/ok/ep1", TB),
            "doubled slashes into the store": (f"s3://{world.svc}//store//tenants/ta", TB),
            "a tenant with no S3 roots at all": (f"s3://{world.media_ta}/ok/ep1", {"X-API-Key": "key-tc"}),
        }
        results = {name: post_s3(c, url, headers) for name, (url, headers) in {**allowed, **forbidden}.items()}
    wrong = {n: (r.status_code, r.text[:120]) for n, r in results.items() if n in allowed and r.status_code != 202}
    wrong |= {n: (r.status_code, r.text[:120]) for n, r in results.items() if n in forbidden and not refused(r)}
    assert not wrong, wrong
    stored = JobRepository.from_url(SOURCES_REDIS).get_episode(results["own root, bucket in capitals, trailing slash"]
                                                              .json()["episode_id"])
    assert stored.source.location == f"s3://{world.media_tb}/ep1"  # normalised before it is stored and read


def test_folder_sources_matrix(world: World):
    f = world.folders
    tc, td = {"X-API-Key": "key-tc"}, {"X-API-Key": "key-td"}
    with TestClient(create_app(world.local_settings)) as c:
        ep_a = upload(c, TA)["episode_id"]
        a_input = world.store_root / "tenants" / "ta" / "episodes" / ep_a / "input"
        assert (a_input / "images" / "a.jpg").is_file()
        allowed = {"own root": (str(f / "tb" / "ep1"), TB), "trailing slash": (f"{f}/tb/ep1/", TB),
                   "doubled slashes": (f"{f}//tb//ep1", TB), "'..' that stays inside": (f"{f}/tb/x/../ep1", TB),
                   "no own roots: its own folder under the allowed roots": (str(f / "tc" / "ep1"), tc)}
        forbidden = {"no own roots: another tenant's folder under the allowed roots": (str(f / "ta" / "ep1"), tc),
                     "no own roots: the allowed root itself": (str(f), tc),
                     "no own roots: '..' out of its own folder": (f"{f}/tc/../tb/ep1", tc),
                     "no own roots: a symlink out of its own folder": (str(f / "tc" / "link"), tc),
                     "a tenant id that climbs ('../folders/ta'): no folder of its own": (str(f / "ta" / "ep1"), td),
                     "a tenant id that climbs: nor the allowed root": (str(f / "tc" / "ep1"), td),
                     "a tenant with own roots: another's folder under the allowed roots": (str(f / "tc" / "ep1"), TB),
                     "other tenant's folder": (str(f / "ta" / "ep1"), TB),
                     "the parent of both tenants": (str(f), TB),
                     "'..' into the other tenant": (f"{f}/tb/../ta/ep1", TB),
                     "a symlink into the other tenant": (str(f / "tb" / "link"), TB),
                     "the store root, though under the tenant's root": (str(world.store_root), TB),
                     "another tenant's upload in the store": (str(a_input), TB),
                     "own upload in the store": (str(a_input), TA),
                     "a folder above the store": (str(f / "tb"), TB),
                     "the work dir, though under the tenant's root": (str(world.work_dir), TB),
                     "a materialised episode in the work dir": (str(world.work_dir / "sitcoms3d-job-x" / "episode"), TB),
                     "root of the file system": ("/", TB)}
        results = {name: post_folder(c, path, headers) for name, (path, headers) in {**allowed, **forbidden}.items()}
    wrong = {n: (r.status_code, r.text[:160]) for n, r in results.items()
             if (n in allowed and r.status_code != 202) or (n in forbidden and not refused(r))}
    assert not wrong, wrong


def edit_source(repo: JobRepository, episode_id: str, kind: str, location: str) -> None:
    ep = repo.get_episode(episode_id)
    ep.source.kind, ep.source.location = kind, location
    repo.r.set(repo._key("episode", ep.id), ep.model_dump_json())  # as an attacker with Redis access would


@pytest.mark.parametrize("kind", ["folder", "s3", "upload"])
@pytest.mark.parametrize("key", ["key-tb", "key-tc"])  # a tenant with its own roots, one with none
def test_the_worker_refuses_a_source_edited_in_redis(world: World, tmp_path, kind, key):
    settings = world.settings if kind != "folder" else world.local_settings
    repo = JobRepository.from_url(SOURCES_REDIS)
    with TestClient(create_app(settings)) as c:
        ep_a = upload(c, TA)["episode_id"]
        ids = upload(c, {"X-API-Key": key})
    a_input = f"tenants/ta/episodes/{ep_a}/input/"
    location = {"folder": str(world.folders / "ta" / "ep1"),
                "s3": f"s3://{world.svc}/store/{a_input}",
                "upload": a_input}[kind]
    edit_source(repo, ids["episode_id"], kind, location)
    store = build_store(settings)
    episode = repo.get_episode(ids["episode_id"])
    scratch = tmp_path / "scratch"
    with pytest.raises(Exception) as caught:
        materialize_episode(episode, PrefixedStore(store, episode.artifact_prefix()), scratch, settings)
    assert getattr(caught.value, "code", None) == ErrorCode.PATH_NOT_ALLOWED, caught.value
    assert not scratch.exists()
    state = run_job(ids["stage_job_ids"]["ingest"], settings.model_copy(update={"work_dir": tmp_path}), repo, store,
                    lambda job: None)
    job = repo.get_job(ids["stage_job_ids"]["ingest"])
    assert state == JobState.FAILED and job.error.code == ErrorCode.PATH_NOT_ALLOWED, job


def test_tenant_sources_config_is_validated():
    with pytest.raises(ValueError):
        Settings(tenant_sources={"ta": {"s3": ["http://x/y"]}})
    with pytest.raises(ValueError):
        Settings(tenant_sources={"ta": {"s3": [], "folders": ["/x"]}})  # unknown key refused
