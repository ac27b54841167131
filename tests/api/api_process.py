"""A real `sitcoms3d serve` process over a NeRF-only episode, for tests and benches that need the API as a process
(SIGTERM handling, latency under load): the NeRF trained a few steps (a render costs as much per pixel as with a
trained one), its episode recorded in a given Redis, the server started on a free port."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import httpx
import torch

from services.api.services.episodes import new_episode_records
from services.nerf.scene_box import SceneBox, SceneBoxConfig
from services.nerf.trainer import train
from services.pipeline.options import PipelineOptions
from services.pipeline.registry import plan_stages
from shared.contracts import artifacts as keys
from shared.contracts.jobs import EpisodeRecord, EpisodeSource, Stage
from shared.jobs.repository import JobRepository
from shared.stage_context import SilentContext
from tests.conftest import REPO_ROOT, free_port
from tests.nerf.nerf_testkit import (
    SyntheticScene,
    dataset_of,
    make_scene,
    small_trainer_config,
)

API_KEY = "key-acme"


def trained_nerf(out: Path) -> SyntheticScene:
    """A small synthetic scene and a NeRF trained 5 steps on it, its checkpoint under `out`."""
    torch.set_num_threads(1)
    scene = make_scene(num_train=4, size=24)
    box = SceneBox.from_points(scene.points, config=SceneBoxConfig(margin=0.05))
    train(small_trainer_config(max_steps=5), dataset_of(scene, scene.train_names, box), SilentContext(),
          out / keys.NERF_CHECKPOINT)
    return scene


def nerf_episode(redis_url: str, store_root: Path, nerf_out: Path) -> EpisodeRecord:
    """Tenant acme's episode whose nerf stage's artifacts are those under `nerf_out`."""
    episode, jobs = new_episode_records("acme", EpisodeSource(kind="folder", location="/never/read"),
                                        plan_stages([Stage.NERF]), PipelineOptions())
    JobRepository.from_url(redis_url).create_episode(episode, jobs)
    shutil.copytree(nerf_out, store_root / episode.artifact_prefix())
    return episode


def serve_api(redis_url: str, store_root: Path, work: Path, log: Path, env: dict[str, str] | None = None,
              args: tuple[str, ...] = ()) -> tuple[subprocess.Popen, str]:
    """`sitcoms3d serve` in its own session (kill its group to end it), tenant acme's key `API_KEY`, renders on
    the CPU on one thread; returns the process and its URL once /healthz answers."""
    port = free_port()
    full_env = {**os.environ, "PYTHONPATH": str(REPO_ROOT), "SITCOMS3D_REDIS_URL": redis_url,
                "SITCOMS3D_STORE_ROOT": str(store_root), "SITCOMS3D_WORK_DIR": str(work),
                "SITCOMS3D_API_KEYS": f"{API_KEY}:acme", "SITCOMS3D_RENDER_DEVICE": "cpu", "OMP_NUM_THREADS": "1",
                **(env or {})}
    api = subprocess.Popen([sys.executable, "-m", "services.cli.main", "serve", "--port", str(port), *args],
                           cwd=REPO_ROOT, env=full_env, stdout=open(log, "ab"),  # noqa: SIM115 - the child holds it
                           stderr=subprocess.STDOUT,
                           start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_healthy(url, api, log)
    except BaseException:
        api.kill()
        api.wait()
        raise
    return api, url


def wait_healthy(url: str, api: subprocess.Popen, log: Path) -> None:
    deadline = time.time() + 90
    while time.time() < deadline and api.poll() is None:
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise RuntimeError(log.read_text()[-3000:])


def render_request(scene: SyntheticScene, side: int) -> dict:
    """A POST /render body: the scene's first training camera, scaled to `side` x `side` pixels."""
    frame = scene.cameras.by_name()[scene.train_names[0]]
    K, s = frame.K(), side / frame.width
    return {"width": side, "height": side, "fx": K[0, 0] * s, "fy": K[1, 1] * s, "cx": K[0, 2] * s,
            "cy": K[1, 2] * s, "camtoworld": frame.camtoworld}
