"""The reaper's lost-task pass against a deep queue: how long one pass takes, and how much of it the workers repeat.

    python -m bench.ops.reaper_pass [--messages 10000] [--reapers 3] [--repeats 3] [--out FILE]

A private redis-server holds `--messages` queued stage jobs (real records, one real Celery message each, all sent
more than a lease TTL ago: a backlog the reaper must check on every pass). Times, per pass: the broker lookup
alone (`broker_lookup`, which of the jobs have a message), a whole `resend_lost` pass, and a round of passes by
`--reapers` reapers (one per worker process, as ReaperThread runs them). Nothing is lost, so a correct pass re-sends
nothing; the bench checks that too. Prints a table and writes JSON (default bench/results/reaper_pass.json).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from services.api.services.episodes import new_episode_records
from services.pipeline.options import PipelineOptions
from services.worker import reaper
from shared.config import Settings
from shared.contracts.jobs import EpisodeSource, Stage
from shared.jobs.queue import enqueue, make_celery
from shared.jobs.repository import JobRepository
from tests.worker.redis_server import RedisServer


def fill(repo: JobRepository, settings: Settings, n: int) -> list[str]:
    """`n` episodes whose first stage (ingest) is queued, sent, and marked dispatched long ago."""
    celery = make_celery(settings)
    first_ids = []
    for i in range(n):
        episode, jobs = new_episode_records("bench", EpisodeSource(kind="folder", location=f"/nowhere/{i}"),
                                            [Stage.INGEST], PipelineOptions())
        repo.create_episode(episode, jobs)
        enqueue(celery, jobs[1])
        first_ids.append(jobs[1].id)
    long_ago = time.time() - 10 * settings.lease_ttl_s
    repo.r.zadd(repo._key("dispatched"), {i: long_ago for i in first_ids}, xx=True)
    return first_ids


def round_of_passes(reapers: int, repo: JobRepository, settings: Settings) -> tuple[float, int]:
    """One pass of each of `reapers` reapers as their threads run it (`ReaperThread._pass` where the reaper has one,
    else the two passes ReaperThread._run made before it did): (seconds, passes that looked at the broker)."""
    looked = 0

    def lookup(jobs):
        nonlocal looked
        looked += 1
        return reaper.broker_lookup(repo.r)(jobs)

    threads = [reaper.ReaperThread(repo, settings, lambda job: None, None, lookup) for _ in range(reapers)]
    t0 = time.perf_counter()
    for thread in threads:
        thread._pass()
    seconds = time.perf_counter() - t0
    for thread in threads:  # the next round's reapers start afresh
        repo.release_reaper_turn(thread.owner)
    return seconds, looked


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=10_000)
    ap.add_argument("--reapers", type=int, default=3)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-reaper-") as tmp, RedisServer(Path(tmp)) as server:
        settings = Settings(redis_url=server.url, store_root=Path(tmp) / "store")
        repo = JobRepository.from_url(server.url)
        server_conf = repo.r.config_get("appendfsync")
        repo.r.config_set("appendfsync", "no")  # filling is not what is measured
        t0 = time.perf_counter()
        ids = fill(repo, settings, args.messages)
        fill_s = time.perf_counter() - t0
        repo.r.config_set("appendfsync", server_conf["appendfsync"])
        queued = [repo.get_job(i) for i in ids]
        lookups, passes, rounds, resent, looked = [], [], [], 0, 0
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            found = reaper.broker_lookup(repo.r)(queued)
            lookups.append(time.perf_counter() - t0)
            assert found == set(ids), f"{len(set(ids) - found)} messages not found"
            t0 = time.perf_counter()
            report = reaper.resend_lost(repo, settings, lambda job: None, reaper.broker_lookup(repo.r), {})
            passes.append(time.perf_counter() - t0)
            resent += len(report.resent) + len(report.failed)
            seconds, looked = round_of_passes(args.reapers, repo, settings)
            rounds.append(seconds)
    result = {
        "messages": args.messages, "reapers": args.reapers, "repeats": args.repeats, "fill_s": round(fill_s, 1),
        "lookup_s": round(statistics.median(lookups), 3), "pass_s": round(statistics.median(passes), 3),
        "round_s": round(statistics.median(rounds), 3), "round_broker_scans": looked, "wrongly_resent": resent,
    }
    print(f"{'messages':>9} {'lookup s':>9} {'pass s':>8} {'round of ' + str(args.reapers) + ' s':>13} "
          f"{'scans/round':>11} {'wrongly resent':>14}")
    print(f"{args.messages:>9} {result['lookup_s']:>9.3f} {result['pass_s']:>8.3f} {result['round_s']:>13.3f} "
          f"{looked:>11} {resent:>14}")
    write_result(result, args.out, "reaper_pass")
    return result


if __name__ == "__main__":
    main()
