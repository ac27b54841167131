"""`/healthz` latency of a real API process while a large upload and a render run (issue 15: p99 <= 50 ms).

One `sitcoms3d serve` process on loopback, against a private redis-server, with the service's default upload and
render limits; an episode whose NeRF is trained a few steps (a render costs the same per pixel as with a trained
one). Phases, each probing `/healthz` every 10 ms from its own client:

* idle: nothing else;
* upload: a chunked multipart upload of `--upload-mib` MiB in two files (no Content-Length), sent as fast as the
  server reads it;
* upload + render: the same upload while a `--render-side`² POST /render runs (up to the render time limit).

Prints p50 / p99 / max per phase and writes JSON (default bench/results/health_latency.json).

    python -m bench.ops.health_latency [--upload-mib 800] [--render-side 1024] [--out FILE]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np

from bench.common import write_result
from tests.api.api_process import (
    API_KEY,
    nerf_episode,
    render_request,
    serve_api,
    trained_nerf,
)
from tests.worker.redis_server import RedisServer

BOUNDARY = "sitcoms3dhealthbench"
MiB = 1 << 20
GOAL_P99_S = 0.050


def multipart_files(total_bytes: int, files: int = 2, chunk: int = MiB) -> Iterator[bytes]:
    """A chunked multipart body of `files` video parts adding up to `total_bytes`."""
    per_file = total_bytes // files
    block = b"\x00" * chunk
    for i in range(files):
        yield (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"files\"; filename=\"part{i}.mp4\"\r\n"
               "Content-Type: video/mp4\r\n\r\n").encode()
        for _ in range(per_file // chunk):
            yield block
        yield b"\r\n"
    yield f"--{BOUNDARY}--\r\n".encode()


def probe_health(url: str, keep_going: threading.Event, minimum: int = 50) -> list[float]:
    """Seconds per GET /healthz, every 10 ms, while `keep_going` is set (and at least `minimum` probes)."""
    latencies: list[float] = []
    with httpx.Client(timeout=10) as client:
        while keep_going.is_set() or len(latencies) < minimum:
            t0 = time.perf_counter()
            response = client.get(f"{url}/healthz")
            latencies.append(time.perf_counter() - t0)
            if response.status_code != 200:
                raise RuntimeError(f"healthz answered {response.status_code}: {response.text}")
            time.sleep(0.01)
    return latencies


def summary(latencies: list[float]) -> dict:
    ms = np.asarray(latencies) * 1000
    return {"probes": int(ms.size), "p50_ms": float(np.percentile(ms, 50)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max())}


def run_phase(url: str, workloads: list) -> tuple[dict, list]:
    """Probe health while every workload (a callable returning its result) runs in its own thread."""
    results: list = [None] * len(workloads)
    busy = threading.Event()
    busy.set()

    def run(i: int, work) -> None:
        results[i] = work()

    threads = [threading.Thread(target=run, args=(i, w)) for i, w in enumerate(workloads)]
    for t in threads:
        t.start()
    if not workloads:
        threading.Timer(3.0, busy.clear).start()
    else:
        threading.Thread(target=lambda: ([t.join() for t in threads], busy.clear())).start()
    return summary(probe_health(url, busy)), results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--upload-mib", type=int, default=800, help="the upload's size, in two files")
    ap.add_argument("--render-side", type=int, default=1024, help="the render's width and height in pixels")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    root = Path(tempfile.mkdtemp(prefix="health_latency_"))
    try:
        nerf_out = root / "nerf"
        scene = trained_nerf(nerf_out)
        store_root, work = root / "store", root / "work"
        work.mkdir()
        with RedisServer(root) as server:
            episode = nerf_episode(server.url, store_root, nerf_out)
            api, url = serve_api(server.url, store_root, work, root / "api.log")
            try:
                headers = {"X-API-Key": API_KEY}
                render_body = render_request(scene, args.render_side)

                def upload() -> dict:
                    t0 = time.perf_counter()
                    r = httpx.post(f"{url}/v1/episodes", content=multipart_files(args.upload_mib * MiB),
                                   headers={**headers, "Content-Type": f"multipart/form-data; boundary={BOUNDARY}"},
                                   timeout=600)
                    return {"status": r.status_code, "seconds": time.perf_counter() - t0}

                def render() -> dict:
                    t0 = time.perf_counter()
                    r = httpx.post(f"{url}/v1/episodes/{episode.id}/render", json=render_body, headers=headers,
                                   timeout=600)
                    return {"status": r.status_code, "seconds": time.perf_counter() - t0}

                phases: dict = {}
                phases["idle"], _ = run_phase(url, [])
                phases["upload"], (up,) = run_phase(url, [upload])
                phases["upload"]["work"] = [up]
                phases["upload + render"], both = run_phase(url, [upload, render])
                phases["upload + render"]["work"] = both
            finally:
                api.terminate()
                try:
                    api.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    api.kill()
    finally:
        shutil.rmtree(root, ignore_errors=True)

    print(f"\n/healthz while the API works (upload {args.upload_mib} MiB chunked in 2 files, render "
          f"{args.render_side}x{args.render_side}); goal p99 <= {GOAL_P99_S * 1000:.0f} ms")
    print("phase              probes   p50 ms   p99 ms   max ms   work (status, s)")
    for name, row in phases.items():
        work_txt = ", ".join(f"{w['status']} {w['seconds']:.1f}s" for w in row.get("work", []) if w)
        print(f"{name:18s} {row['probes']:6d} {row['p50_ms']:8.1f} {row['p99_ms']:8.1f} {row['max_ms']:8.1f}   "
              f"{work_txt}")
    worst = max(row["p99_ms"] for row in phases.values())
    result = {"upload_mib": args.upload_mib, "render_side": args.render_side, "phases": phases,
              "goal_p99_ms": GOAL_P99_S * 1000, "meets_goal": worst <= GOAL_P99_S * 1000,
              "load_average": os.getloadavg()}
    print(f"worst p99 {worst:.1f} ms: goal {'met' if result['meets_goal'] else 'NOT met'}; load average "
          f"{result['load_average'][0]:.1f}")
    write_result(result, args.out, "health_latency")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
