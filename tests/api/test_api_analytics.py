"""The analytics endpoints: one frame's gaze and the episode's numbers, with tenancy and the typed errors (stage not
run: 409 missing_artifact naming the job's state; unknown frame: 404). Real Redis (db 11), no worker."""

from __future__ import annotations

import pytest
import redis
from fastapi.testclient import TestClient

from services.api.main import create_app
from shared.config import Settings
from shared.contracts import artifacts as keys
from shared.contracts.analytics import (AnalyticsFile, EpisodeAnalytics, FrameCinematography, FrameGaze, GazeFile,
                                        GazeTarget, Histogram, LooksAt, PersonGaze, ShotLengthStats)
from shared.store.local import LocalStore
from tests.api.test_api import make_folder, post_folder
from tests.api.test_api_errors import error_of
from tests.conftest import folder_roots, redis_db_url

API_REDIS = redis_db_url(11)
ACME = {"X-API-Key": "key-acme"}
GLOBEX = {"X-API-Key": "key-globex"}

GAZE = GazeFile(units="world", metres_per_unit=None, set_targets=False, frames=[
    FrameGaze(image_name="shots/a.jpg", shot="s0", people=[PersonGaze(
        track_id=0, detection=0, origin=(0.0, 0.0, 1.6), direction=(1.0, 0.0, 0.0), direction_camera=(0.0, 0.0, 1.0),
        confidence=0.9, source="body_head", face_towards_camera=False,
        target=GazeTarget(kind="person", track_id=1, part="head", distance=2.0, point=(2.0, 0.0, 1.6)))])])
ANALYTICS = AnalyticsFile(
    units="world", metres_per_unit=None, up=(0.0, 0.0, 1.0), floor_height=0.0, floor_source="people_feet",
    frames=[FrameCinematography(image_name="shots/a.jpg", shot="s0", calibrated=True, fov_h_deg=60.0, fov_v_deg=35.0,
                                focal_35mm=37.5)],
    shots=[], looks_at=[LooksAt(shot="s0", track_id=0, target="person", target_track_id=1, frames=1)],
    episode=EpisodeAnalytics(fov_histogram=Histogram(edges=[55.0, 60.0, 65.0], counts=[0, 1]), shot_scale_counts={},
                             shot_lengths=ShotLengthStats(shots=1, unit="frames", mean=1, median=1, min=1, max=1),
                             screen_time=[], cameras=[], people_floor_points=[]))


@pytest.fixture
def client(tmp_path):
    redis.Redis.from_url(API_REDIS).flushdb()
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store", tenant_sources=folder_roots(tmp_path),
                        api_keys="key-acme:acme,key-globex:globex")
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        body = post_folder(c, make_folder(tmp_path), stages=["analytics"]).json()
        store = LocalStore(settings.store_root / "tenants" / "acme" / "episodes" / body["episode_id"])
        yield c, body["episode_id"], store
    redis.Redis.from_url(API_REDIS).flushdb()


def test_before_the_stage_ran_both_answer_missing_artifact(client):
    c, ep, _ = client
    for url in (f"/v1/episodes/{ep}/analytics", f"/v1/episodes/{ep}/frames/shots/a.jpg/gaze"):
        err = error_of(c.get(url, headers=ACME), 409)
        assert err["code"] == "missing_artifact" and "analytics job: queued" in err["message"], err


def test_a_frame_s_gaze_and_the_episode_s_numbers(client):
    c, ep, store = client
    store.put_json(keys.ANALYTICS_GAZE, GAZE)
    store.put_json(keys.ANALYTICS, ANALYTICS)
    r = c.get(f"/v1/episodes/{ep}/frames/shots/a.jpg/gaze", headers=ACME)
    assert r.status_code == 200, r.text
    assert FrameGaze.model_validate(r.json()) == GAZE.frames[0]
    r = c.get(f"/v1/episodes/{ep}/analytics", headers=ACME)
    assert r.status_code == 200 and r.json()["schema"] == "sitcoms3d.analytics/v1"
    assert AnalyticsFile.model_validate(r.json()) == ANALYTICS


def test_an_unknown_frame_is_404_and_another_tenant_sees_nothing(client):
    c, ep, store = client
    store.put_json(keys.ANALYTICS_GAZE, GAZE)
    err = error_of(c.get(f"/v1/episodes/{ep}/frames/nope.jpg/gaze", headers=ACME), 404)
    assert err["code"] == "not_found" and "nope.jpg" in err["message"]
    assert error_of(c.get(f"/v1/episodes/{ep}/frames/shots/a.jpg/gaze", headers=GLOBEX), 404)["code"] == "not_found"
    assert error_of(c.get(f"/v1/episodes/{ep}/analytics", headers=GLOBEX), 404)["code"] == "not_found"
