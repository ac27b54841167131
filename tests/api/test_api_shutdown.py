"""SIGTERM to a real API process (`sitcoms3d serve`) while a long POST /render runs: the render is abandoned at its
next band (503), the process exits within its graceful-shutdown time, and nothing is left behind. Against a
private redis-server; the NeRF is trained a few steps only (a render takes as long as with a trained one)."""

from __future__ import annotations

import os
import signal
import threading
import time

import httpx
import pytest

from tests.api.api_process import (
    API_KEY,
    nerf_episode,
    render_request,
    serve_api,
    trained_nerf,
)
from tests.worker.redis_server import RedisServer

GRACEFUL_S = 5
SIDE = 1024  # pixels a side: minutes of rendering on a CPU


@pytest.fixture(scope="module")
def nerf(tmp_path_factory):
    out = tmp_path_factory.mktemp("nerf")
    return trained_nerf(out), out


def test_sigterm_during_a_render_exits_promptly_abandons_it_and_leaves_nothing(tmp_path, nerf):
    scene, out = nerf
    store_root, work = tmp_path / "store", tmp_path / "work"
    work.mkdir()
    with RedisServer(tmp_path) as server:
        episode = nerf_episode(server.url, store_root, out)
        api, url = serve_api(server.url, store_root, work, tmp_path / "api.log",
                             env={"SITCOMS3D_RENDER_MAX_PIXELS": str(SIDE * SIDE), "SITCOMS3D_RENDER_TIME_LIMIT_S": "600",
                                  "SITCOMS3D_RENDER_BAND_PIXELS": "4096"},
                             args=("--graceful-shutdown-s", str(GRACEFUL_S)))
        try:
            body = render_request(scene, SIDE)
            answer: dict = {}

            def render() -> None:
                try:
                    answer["response"] = httpx.post(f"{url}/v1/episodes/{episode.id}/render", json=body,
                                                    headers={"X-API-Key": API_KEY}, timeout=300)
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
