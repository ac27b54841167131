"""The scene and render endpoints on a tiny trained NeRF (Redis db 12; no worker consumes here)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import redis
import torch
from fastapi.testclient import TestClient

from services.api.main import create_app
from services.nerf.export import density_grid, render_camera
from services.nerf.scene_box import SceneBox, SceneBoxConfig
from services.nerf.trainer import load_model, train
from shared.config import Settings
from shared.contracts import artifacts as keys
from shared.contracts.scene import NerfTraining, SceneInfo, SelectedViews
from shared.stage_context import SilentContext
from tests.nerf.nerf_testkit import dataset_of, make_scene, small_trainer_config
from tests.conftest import folder_roots, redis_db_url

API_REDIS = redis_db_url(12)
ACME = {"X-API-Key": "key-acme"}
GLOBEX = {"X-API-Key": "key-globex"}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Artifacts of the NeRF stage for a ring of 40 px views whose exposure grows from frame to frame."""
    torch.set_num_threads(1)
    scene = make_scene(num_train=8, size=40)
    gains = np.linspace(0.6, 1.2, len(scene.train_names))
    images = dict(scene.images)
    for g, name in zip(gains, scene.train_names):
        images[name] = np.clip(scene.images[name] * g + 0.5, 0, 255).astype(np.uint8)
    scene = dataclasses.replace(scene, images=images)
    box = SceneBox.from_points(scene.points, config=SceneBoxConfig(margin=0.05))
    out = tmp_path_factory.mktemp("nerf_artifacts")
    result = train(small_trainer_config(max_steps=200), dataset_of(scene, scene.train_names, box), SilentContext(),
                   out / keys.NERF_CHECKPOINT)  # also writes nerf/scene_box.json beside it
    (out / keys.CAMERAS).write_text(scene.cameras.to_json())
    (out / keys.NERF_VIEWS).write_text(SelectedViews(views=scene.train_names).model_dump_json())
    (out / keys.NERF_TRAINING).write_text(NerfTraining(
        steps=result.steps, train_seconds=result.wall_time_s, final_psnr=result.final_psnr,
        final_loss=result.final_loss, stopped_by=result.stopped_by,
        curve=result.curve).model_dump_json())
    density_grid(load_model(out / keys.NERF_CHECKPOINT, "cpu")[0], 16).save(out / keys.NERF_DENSITY_GRID)
    return scene, out


@pytest.fixture
def client(tmp_path):
    redis.Redis.from_url(API_REDIS).flushdb()
    folder = tmp_path / "episodes" / "ep"
    folder.mkdir(parents=True)
    (folder / "a.jpg").write_bytes(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                        tenant_sources=folder_roots(tmp_path / "episodes"),
                        api_keys="key-acme:acme,key-globex:globex", render_max_pixels=64 * 64)
    with TestClient(create_app(settings)) as c:
        r = c.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)},
                                         "stages": ["sfm", "nerf"]}, headers=ACME)
        assert r.status_code == 202, r.text
        yield c, settings.store_root / "tenants" / "acme" / "episodes" / r.json()["episode_id"], r.json()["episode_id"]
    redis.Redis.from_url(API_REDIS).flushdb()


@pytest.fixture
def staged(client, trained):
    c, prefix, ep = client
    shutil.copytree(trained[1], prefix, dirs_exist_ok=True)
    return c, ep, trained[0]


def camera_body(scene, name: str, **extra) -> dict:
    frame = scene.cameras.by_name()[name]
    K = frame.K()
    return {"width": frame.width, "height": frame.height, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2],
            "cy": K[1, 2], "camtoworld": frame.camtoworld, **extra}


def post_render(c, ep, body, headers=ACME):
    return c.post(f"/v1/episodes/{ep}/render", json=body, headers=headers)


def decode(response, flags=cv2.IMREAD_COLOR) -> np.ndarray:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    return cv2.imdecode(np.frombuffer(response.content, np.uint8), flags)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(float) - b.astype(float)) ** 2)))


def test_before_training_the_scene_is_a_conflict(client):
    c, _, ep = client
    for r in (c.get(f"/v1/episodes/{ep}/scene", headers=ACME),
              c.post(f"/v1/episodes/{ep}/render", headers=ACME, json={
                  "width": 8, "height": 8, "fx": 8, "fy": 8, "cx": 4, "cy": 4, "camtoworld": np.eye(4).tolist()})):
        assert r.status_code == 409 and r.json()["error"]["code"] == "missing_artifact"
        assert "nerf job: queued" in r.json()["error"]["message"]


def test_scene_reports_box_training_views_and_grid(staged, trained):
    c, ep, scene = staged
    r = c.get(f"/v1/episodes/{ep}/scene", headers=ACME)
    assert r.status_code == 200, r.text
    info = SceneInfo.model_validate(r.json())
    box = SceneBox.from_points(scene.points, config=SceneBoxConfig(margin=0.05))
    assert np.allclose(info.scene_box.aabb_min, box.aabb_min) and np.allclose(info.scene_box.aabb_max, box.aabb_max)
    w2m = np.asarray(info.scene_box.world_to_model)
    assert np.allclose(w2m @ np.append(box.center, 1.0), [0, 0, 0, 1])
    assert info.training.steps == 200 and info.training.stopped_by == "max_steps"
    assert info.views == scene.train_names and info.appearance_frames == scene.train_names
    assert info.density_grid is not None and info.density_grid.shape == (16, 16, 16)
    corner = np.asarray(info.density_grid.world_to_grid) @ np.append(box.aabb_min, 1.0)
    assert np.allclose(corner[:3], -0.5)  # the box's corner is half a voxel before the first centre
    assert info.artifacts.density_grid == keys.NERF_DENSITY_GRID and info.artifacts.video is None
    assert c.get(f"/v1/episodes/{ep}/scene", headers=GLOBEX).status_code == 404
    assert c.get(f"/v1/episodes/{ep}/scene").status_code == 401


def test_render_of_a_training_camera_matches_its_frame(staged):
    c, ep, scene = staged
    name = scene.train_names[3]
    rgb = decode(post_render(c, ep, camera_body(scene, name, appearance_frame=name)))
    truth = cv2.cvtColor(scene.images[name], cv2.COLOR_RGB2BGR)
    assert rgb.shape == truth.shape == (40, 40, 3)
    flat = np.broadcast_to(truth.reshape(-1, 3).mean(0), truth.shape)
    ours, baseline = psnr(rgb, truth), psnr(flat, truth)
    assert ours > baseline + 5, (ours, baseline)
    # A smaller image of the same camera: the size asked for.
    body = camera_body(scene, name)
    body.update(width=20, height=10, fx=body["fx"] / 2, fy=body["fy"] / 2, cx=9.5, cy=4.5)
    assert decode(post_render(c, ep, body)).shape == (10, 20, 3)


def test_appearance_frames_change_the_look(staged):
    c, ep, scene = staged
    view = scene.train_names[4]
    dark = decode(post_render(c, ep, camera_body(scene, view, appearance_frame=scene.train_names[0])))
    bright = decode(post_render(c, ep, camera_body(scene, view, appearance_frame=scene.train_names[-1])))
    mean = decode(post_render(c, ep, camera_body(scene, view)))
    assert bright.mean() > dark.mean() + 3, (dark.mean(), bright.mean())
    assert dark.mean() < mean.mean() < bright.mean()


def test_depth_output_is_16_bit_millimetres(staged):
    c, ep, scene = staged
    name = scene.train_names[2]
    depth = decode(post_render(c, ep, camera_body(scene, name, output="depth")), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and depth.shape == (40, 40)
    frame = scene.cameras.by_name()[name]
    v, u = np.mgrid[0:40, 0:40]
    rays = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1) @ np.linalg.inv(frame.K()).T  # pixel centres
    true_z = scene.depths[name] / np.linalg.norm(rays, axis=-1)  # ray length -> z
    hit = np.isfinite(true_z)  # rays that meet the set
    seen = (depth > 0) & hit
    assert seen.sum() > 0.6 * hit.sum()
    ratio = np.median(depth[seen] / 1000.0 / true_z[seen])
    assert 0.7 < ratio < 1.3, ratio  # world units x 1000 (model units or metres would be off by > 2x)


def test_bad_render_requests_are_refused(staged):
    c, ep, scene = staged
    name = scene.train_names[0]
    r = post_render(c, ep, camera_body(scene, name, appearance_frame="nope.png"))
    assert r.status_code == 422 and "nope.png" in r.json()["error"]["message"]
    assert "appearance_frames" in r.json()["error"]["message"]
    r = post_render(c, ep, {**camera_body(scene, name), "width": 100, "height": 100})
    assert r.status_code == 422 and "10000 pixels" in r.json()["error"]["message"]
    squashed = np.diag([1.0, 2.0, 1.0, 1.0]).tolist()
    assert post_render(c, ep, {**camera_body(scene, name), "camtoworld": squashed}).status_code == 422
    assert post_render(c, ep, {**camera_body(scene, name), "fx": -1}).status_code == 422
    assert post_render(c, ep, camera_body(scene, name), headers=GLOBEX).status_code == 404


def test_a_banded_render_equals_the_whole_image(trained):
    from services.api.services.scene import RenderGate, render_bands

    scene, out = trained
    model = load_model(out / keys.NERF_CHECKPOINT, "cpu")[0]
    frame = scene.cameras.by_name()[scene.train_names[1]]
    whole = render_camera(model, frame.K(), frame.c2w(), 40, 40)
    with RenderGate(1).slot(time_limit_s=float("inf")) as budget:
        banded = render_bands(model, frame.K(), frame.c2w(), 40, 40, None, band_pixels=7 * 40, budget=budget)
    assert banded.rgb.shape == (40, 40, 3)
    assert np.abs(banded.rgb.astype(int) - whole.rgb.astype(int)).max() <= 1
    assert np.allclose(banded.depth, whole.depth, atol=1e-3)


def test_renders_are_bounded_in_concurrency_and_time(staged, monkeypatch):
    c, ep, scene = staged
    svc = c.app.state.services
    body = camera_body(scene, scene.train_names[0])
    with svc.render_gate.slot(60):  # another request holds the only slot
        busy = post_render(c, ep, body)
    assert busy.status_code == 503 and busy.json()["error"]["code"] == "transient" and "Retry-After" in busy.headers
    assert post_render(c, ep, body).status_code == 200  # the slot is free again
    monkeypatch.setattr(svc.settings, "render_time_limit_s", 1e-9)
    slow = post_render(c, ep, body)
    assert slow.status_code == 422 and "time budget" in slow.json()["error"]["message"], slow.text
