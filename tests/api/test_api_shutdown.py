"""SIGTERM to a real API process (`sitcoms3d serve`) while a long POST /render runs: the render is abandoned at its
next band (503), the process exits within its graceful-shutdown time, and nothing is left behind. Against a
private redis-server; the NeRF is trained a few steps only (a render takes as long as with a trained one)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import httpx
import pytest
import torch

from services.api.services.episodes import new_episode_records
from services.nerf.scene_box import SceneBox, SceneBoxConfig
from services.nerf.trainer import train
from services.pipeline.options import PipelineOptions
from services.pipeline.registry import plan_stages
from shared.contracts import artifacts as keys
from shared.contracts.jobs import EpisodeSource, Stage
from shared.jobs.repository import JobRepository
from shared.stage_context import SilentContext
from tests.conftest import REPO_ROOT, free_port
from tests.nerf.nerf_testkit import dataset_of, make_scene, small_trainer_config
from tests.worker.redis_server import RedisServer

GRACEFUL_S = 5
SIDE = 1024  # pixels a side: minutes of rendering on a CPU


@pytest.fixture(scope="module")
def nerf(tmp_path_factory):
    torch.set_num_threads(1)
    scene = make_scene(num_train=4, size=24)
    box = SceneBox.from_points(scene.points, config=SceneBoxConfig(margin=0.05))
    out = tmp_path_factory.mktemp("nerf")
    train(small_trainer_config(max_steps=5), dataset_of(scene, scene.train_names, box), SilentContext(),
          out / keys.NERF_CHECKPOINT)
    return scene, out


def wait_healthy(url: str, api: subprocess.Popen, log) -> None:
    deadline = time.time() + 90
    while time.time() < deadline and api.poll() is None:
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise RuntimeError(log.read_text()[-3000:])


def test_sigterm_during_a_render_exits_promptly_abandons_it_and_leaves_nothing(tmp_path, nerf):
    scene, out = nerf
    store_root, work = tmp_path / "store", tmp_path / "work"
    work.mkdir()
    with RedisServer(tmp_path) as server:
        episode, jobs = new_episode_records("acme", EpisodeSource(kind="folder", location="/never/read"),
                                            plan_stages([Stage.NERF]), PipelineOptions())
        JobRepository.from_url(server.url).create_episode(episode, jobs)
        shutil.copytree(out, store_root / episode.artifact_prefix())
        port, log = free_port(), tmp_path / "api.log"
        env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "SITCOMS3D_REDIS_URL": server.url,
               "SITCOMS3D_STORE_ROOT": str(store_root), "SITCOMS3D_WORK_DIR": str(work),
               "SITCOMS3D_API_KEYS": "key-acme:acme", "SITCOMS3D_RENDER_MAX_PIXELS": str(SIDE * SIDE),
               "SITCOMS3D_RENDER_TIME_LIMIT_S": "600", "SITCOMS3D_RENDER_BAND_PIXELS": "4096",
               "SITCOMS3D_RENDER_DEVICE": "cpu", "OMP_NUM_THREADS": "1"}
        api = subprocess.Popen([sys.executable, "-m", "services.cli.main", "serve", "--port", str(port),
                                "--graceful-shutdown-s", str(GRACEFUL_S)], cwd=REPO_ROOT, env=env,
                               stdout=open(log, "ab"), stderr=subprocess.STDOUT, start_new_session=True)
        try:
            url = f"http://127.0.0.1:{port}"
            wait_healthy(url, api, log)
            frame = scene.cameras.by_name()[scene.train_names[0]]
            K, s = frame.K(), SIDE / frame.width
            body = {"width": SIDE, "height": SIDE, "fx": K[0, 0] * s, "fy": K[1, 1] * s, "cx": K[0, 2] * s,
                    "cy": K[1, 2] * s, "camtoworld": frame.camtoworld}
            answer: dict = {}

            def render() -> None:
                try:
                    answer["response"] = httpx.post(f"{url}/v1/episodes/{episode.id}/render", json=body,
                                                    headers={"X-API-Key": "key-acme"}, timeout=300)
                except httpx.HTTPError as exc:
                    answer["error"] = exc

            client = threading.Thread(target=render)
            client.start()
            time.sleep(5)  # the model is loaded and the bands are being rendered
            assert client.is_alive() and not answer, answer
            api.send_signal(signal.SIGTERM)
            sent = time.monotonic()
            api.wait(timeout=GRACEFUL_S + 30)
            took = time.monotonic() - sent
            client.join(timeout=10)
        finally:
            if api.poll() is None:
                os.killpg(api.pid, signal.SIGKILL)
                api.wait()
    assert took < GRACEFUL_S + 15, took  # within the graceful wait: not the render's 600 s budget
    # abandoned at its next band and answered in the documented shape, not cancelled at the wait's end (a 500)
    response = answer.get("response")
    assert response is not None and response.status_code == 503, answer
    assert "abandoned" in response.json()["error"]["message"] and "Retry-After" in response.headers
    with pytest.raises(ProcessLookupError):
        os.killpg(api.pid, 0)  # no process of the server's session is left
    assert list(work.iterdir()) == []  # the checkpoint's temporary copy is gone
