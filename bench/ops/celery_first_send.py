"""What the product's first Celery send costs a fresh process that has imported the API (`services.api.main`): the
part of a fresh API's first upload that holds the GIL in the request thread. Each round in a fresh interpreter,
against a Redis database of its own (flushed), beside the second send.

    python -m bench.ops.celery_first_send [--redis-url redis://127.0.0.1:6379/15] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import redis

from bench.common import write_result

ONE_ROUND = """
import json, sys, time
import services.api.main  # noqa: F401  (what a served API has imported before its first request)
from shared.config import Settings
from shared.jobs.queue import make_celery
celery = make_celery(Settings(redis_url=sys.argv[1]))
times = []
for task_id in ("first", "second"):
    t0 = time.perf_counter()
    celery.send_task("bench.celery_first_send", args=["x"], queue="bench_celery_first_send", task_id=task_id)
    times.append(time.perf_counter() - t0)
print(json.dumps({"first_send_s": times[0], "second_send_s": times[1]}))
"""


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/15")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rounds = []
    for _ in range(args.rounds):
        done = subprocess.run([sys.executable, "-c", ONE_ROUND, args.redis_url], check=True, capture_output=True,
                              text=True)
        rounds.append(json.loads(done.stdout.strip().splitlines()[-1]))
        redis.Redis.from_url(args.redis_url).flushdb()
    print(f"{'first send s':>13s} {'second send s':>14s}")
    for r in rounds:
        print(f"{r['first_send_s']:13.3f} {r['second_send_s']:14.3f}")
    result = {"redis_url": args.redis_url, "rounds": rounds}
    write_result(result, args.out, "celery_first_send")
    return result


if __name__ == "__main__":
    main()
