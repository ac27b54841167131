"""Multipart uploads against a real uvicorn server: limits enforced while the body streams, staging cleaned up,
the event loop kept free."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis
import uvicorn

from services.api.main import create_app
from shared.config import Settings
from tests.api.test_api import API_REDIS, jpeg_bytes
from tests.conftest import free_port

BOUNDARY = "sitcoms3dboundary"
MiB = 1 << 20


@pytest.fixture
def server(tmp_path: Path):
    redis.Redis.from_url(API_REDIS).flushdb()
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store", allowed_roots=[tmp_path],
                        api_keys="key-acme:acme", work_dir=tmp_path / "work", max_upload_file_bytes=8 * MiB,
                        max_upload_bytes=24 * MiB)
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    deadline = time.time() + 30
    while not srv.started:
        assert time.time() < deadline, "server did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", settings
    srv.should_exit = True
    thread.join(timeout=10)
    redis.Redis.from_url(API_REDIS).flushdb()


class CountingBody:
    """A chunked multipart body (no Content-Length) of one file part of `size` bytes; counts what was sent."""

    def __init__(self, size: int, chunk: int = 256 * 1024, name: str = "big.jpg", pause_s: float = 0.0) -> None:
        self.size, self.chunk, self.name, self.pause_s, self.sent = size, chunk, name, pause_s, 0

    def __iter__(self) -> Iterator[bytes]:
        yield (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"files\"; filename=\"{self.name}\"\r\n"
               "Content-Type: image/jpeg\r\n\r\n").encode()
        block = b"\xff" * self.chunk
        while self.sent < self.size:
            self.sent += self.chunk
            yield block
            time.sleep(self.pause_s)  # a slow client: the upload lasts while health is probed
        yield f"\r\n--{BOUNDARY}--\r\n".encode()


def post_stream(url: str, body: CountingBody) -> httpx.Response | None:
    headers = {"X-API-Key": "key-acme", "Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}
    try:
        return httpx.post(f"{url}/v1/episodes", content=iter(body), headers=headers, timeout=60)
    except httpx.HTTPError:  # the server answered and closed while the client was still sending
        return None


def test_an_oversized_chunked_upload_is_refused_within_the_first_limit(server, tmp_path):
    url, settings = server
    body = CountingBody(size=1 << 30)  # 1 GiB announced by nothing: no Content-Length
    t0 = time.perf_counter()
    r = post_stream(url, body)
    assert r is None or (r.status_code == 413 and r.json()["error"]["code"] == "file_too_large"), r and r.text
    # refused after about one file limit (8 MiB) of bytes, plus what the sockets buffered: never the whole GiB
    assert body.sent <= settings.max_upload_file_bytes + 16 * MiB, body.sent
    assert time.perf_counter() - t0 < 30
    assert list((tmp_path / "work" / "sitcoms3d-uploads").iterdir()) == []  # the staging folder is gone
    assert not (tmp_path / "store" / "tenants").exists()


def test_health_answers_while_a_large_upload_streams(server, tmp_path):
    url, settings = server
    body = CountingBody(size=7 * MiB, chunk=32 * 1024, name="a.mp4", pause_s=0.005)
    result: dict = {}
    upload = threading.Thread(target=lambda: result.update(r=post_stream(url, body)))
    upload.start()
    latencies = []
    with httpx.Client(timeout=10) as client:
        while upload.is_alive() or len(latencies) < 20:
            t0 = time.perf_counter()
            client.get(f"{url}/healthz")
            latencies.append(time.perf_counter() - t0)
            time.sleep(0.01)
    upload.join()
    assert result["r"] is not None and result["r"].status_code == 202, result["r"] and result["r"].text
    assert float(np.percentile(latencies, 99)) < 0.25, sorted(latencies)[-5:]
    assert list((tmp_path / "work" / "sitcoms3d-uploads").iterdir()) == []
    stored = list((tmp_path / "store" / "tenants" / "acme" / "episodes").glob("*/input/a.mp4"))
    assert len(stored) == 1 and stored[0].stat().st_size == body.sent


def test_a_small_upload_is_stored_once_with_its_names(server, tmp_path):
    url, _ = server
    files = [("files", ("shot1/a.jpg", jpeg_bytes(1), "image/jpeg")), ("files", ("shot1/b.jpg", jpeg_bytes(2), "image/jpeg"))]
    r = httpx.post(f"{url}/v1/episodes", files=files, data={"stages": "sfm"}, headers={"X-API-Key": "key-acme"})
    assert r.status_code == 202, r.text
    root = tmp_path / "store" / "tenants" / "acme" / "episodes" / r.json()["episode_id"] / "input" / "shot1"
    assert sorted(p.name for p in root.iterdir()) == ["a.jpg", "b.jpg"]
    assert (root / "a.jpg").read_bytes() == jpeg_bytes(1)


def test_an_upload_is_moved_into_the_store_never_copied(server, tmp_path, monkeypatch):
    """Staging and the store share a file system here: each file is written once (received), then renamed."""
    from shared.store.local import LocalStore

    def no_copy(self, key: str, path: Path) -> None:
        raise AssertionError(f"{key} was copied into the store")

    monkeypatch.setattr(LocalStore, "put_file", no_copy)
    url, _ = server
    body = CountingBody(size=5 * MiB, name="shot1/a.mp4")
    r = post_stream(url, body)
    assert r is not None and r.status_code == 202, r and r.text
    stored = tmp_path / "store" / "tenants" / "acme" / "episodes" / r.json()["episode_id"] / "input" / "shot1" / "a.mp4"
    assert stored.read_bytes() == b"\xff" * body.sent
    assert list((tmp_path / "work" / "sitcoms3d-uploads").iterdir()) == []
