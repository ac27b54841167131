"""The orbit video of the set: a smooth path around the point the cameras look at, written as H.264 MP4 that
headless Chromium plays."""

from __future__ import annotations

import html
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from services.nerf.export import orbit_path, orbit_target, render_orbit_video
from services.nerf.trainer import load_model, train
from shared.stage_context import SilentContext
from tests.nerf.nerf_testkit import dataset_of, small_trainer_config, to_world


@pytest.fixture(scope="module")
def model(scene, scene_box, tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    ckpt = tmp_path_factory.mktemp("video") / "ckpt.pt"
    train(small_trainer_config(max_steps=60), dataset_of(scene, scene.train_names, scene_box), SilentContext(), ckpt)
    return load_model(ckpt, "cpu")[0]


def test_orbit_centres_on_the_looked_at_point_at_the_cameras_distance(scene, scene_box):
    target = orbit_target(scene.cameras, scene_box.center)
    assert np.allclose(target, to_world(np.array([0.0, 0.4, 0.5])), atol=1e-3)  # every camera looks there
    path = orbit_path(scene.cameras, target, 12)
    centres = np.stack([f.c2w()[:3, 3] for f in scene.cameras.registered()])
    dist = np.linalg.norm(centres - target, axis=1).mean()
    for c2w in path:
        assert np.isclose(np.linalg.norm(c2w[:3, 3] - target), dist, rtol=0.1)
        forward = (target - c2w[:3, 3]) / np.linalg.norm(target - c2w[:3, 3])
        assert np.allclose(c2w[:3, 2], forward, atol=1e-6)
    # The cameras span 80 degrees in front of the set: the path sweeps that arc, not behind the walls.
    eyes = np.stack([c[:3, 3] for c in path])
    assert eyes[:, 2].max() < centres[:, 2].max() + 1e-6


def test_video_has_the_frames_and_size_asked_for(model, scene, tmp_path: Path):
    done = []
    out = render_orbit_video(model, scene.cameras, tmp_path / "orbit.mp4", frames=8, width=48,
                             on_frame=lambda i, n: done.append((i, n)))
    assert done[-1] == (8, 8)
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame.astype(np.float32))
    cap.release()
    assert len(frames) == 8
    assert frames[0].shape == (48, 48, 3)  # square cameras: 48 x 48
    stack = np.stack(frames)
    assert stack.std(axis=(1, 2, 3)).min() > 10  # each frame shows the set, not a flat colour
    assert np.abs(stack[1:] - stack[:-1]).mean(axis=(1, 2, 3)).min() > 1  # the camera moves every frame


PLAYER_PAGE = """<!doctype html><html><body><video id="v" muted playsinline src="orbit.mp4"></video>
<pre id="result">pending</pre><script>
const v = document.getElementById("v"), out = document.getElementById("result");
const report = () => { out.textContent = JSON.stringify({readyState: v.readyState, error: v.error && v.error.code,
  width: v.videoWidth, height: v.videoHeight, duration: v.duration}); };
v.addEventListener("loadeddata", report); v.addEventListener("error", report);
v.play().catch(() => {});
</script></body></html>"""


def chromium_plays(video: Path, tmp_path: Path) -> dict:
    """Loads `video` in a <video> element of headless Chromium over a loopback HTTP server; the element's
    readyState, MediaError code and size as the page saw them."""
    import functools
    import http.server
    import re
    import subprocess
    import threading

    site = tmp_path / "site"
    site.mkdir()
    (site / "orbit.mp4").write_bytes(video.read_bytes())
    (site / "index.html").write_text(PLAYER_PAGE)
    class QuietHandler(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args) -> None:
            pass

    handler = functools.partial(QuietHandler, directory=str(site))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        dom = subprocess.run(
            [shutil.which("chromium"), "--headless", "--no-sandbox", "--disable-gpu",
             "--autoplay-policy=no-user-gesture-required",
             f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom",
             f"http://127.0.0.1:{server.server_address[1]}/index.html"],
            capture_output=True, text=True, timeout=120).stdout
    finally:
        server.shutdown()
    found = re.search(r'<pre id="result">(.*?)</pre>', dom, re.S)
    assert found, dom[-2000:]
    return json.loads(html.unescape(found.group(1))) if found.group(1) != "pending" else {"readyState": 0}


@pytest.mark.skipif(shutil.which("chromium") is None,
                    reason="Debian's chromium is not installed (apt-get install -y chromium)")
def test_orbit_video_plays_in_headless_chromium(model, scene, tmp_path: Path):
    """Chromium (Debian's package, 156) plays the orbit: H.264 yuv420p in MP4 with the moov atom first."""
    out = render_orbit_video(model, scene.cameras, tmp_path / "orbit.mp4", frames=8, width=50)
    data = out.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # +faststart
    state = chromium_plays(out, tmp_path)
    assert state["error"] is None, f"MediaError {state['error']}"
    assert state["readyState"] >= 2 and (state["width"], state["height"]) == (50, 50)
