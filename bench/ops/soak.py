"""Crash soak: real Celery workers SIGKILLed at a random point of each stage, and a Redis server killed and restarted
mid-job; prints a table and writes JSON (default bench/results/soak.json).

    python -m bench.ops.soak [--kills 20] [--redis-restarts 5] [--stages sfm,nerf,humans] [--out FILE]

Two workers (every stage queue) run against a private redis-server with an append-only file. Each kill round
submits a small synthetic episode for the stages up to the one under test, waits until that stage has run for a
random share of its clean duration (measured first), SIGKILLs the worker holding the job's lease (with its pool
and COLMAP children) and starts a replacement. A round passes when the job then succeeds, its attempts are
recorded (2, or 1 if the stage ended before the kill landed), the store holds exactly the artifacts the jobs list
(nothing partial or duplicated) and no job is left running.
"""

from __future__ import annotations

import argparse
import random
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from shared.contracts.jobs import STAGE_ORDER, JobState, Stage
from shared.synthetic import generate_episode
from tests.worker.worker_cluster import FAST_SFM, SMALL_EPISODE, TERMINAL, Cluster, Worker

# Small enough for a 2-core machine: NeRF bounded by steps, humans on the stored frames.
OPTIONS = {**FAST_SFM,
           "nerf": {"data": {"downscale": 4}, "grid_resolution": 32, "heldout_renders": 1, "video_frames": 4,
                    "video_width": 32, "views": {"max_views": 12}, "checkpoint_sync_s": 0,
                    "trainer": {"max_steps": 60, "time_budget_s": 300, "checkpoint_interval": 20}}}


def stages_for(stage: Stage) -> list[Stage]:
    return [Stage.SFM] if stage == Stage.SFM else [Stage.SFM, stage]


class Soak:
    def __init__(self, cluster: Cluster, episode_root: Path, seed: int) -> None:
        self.cluster, self.episode_root = cluster, episode_root
        self.rng = random.Random(seed)
        self.n = 0

    def folder(self) -> Path:
        self.n += 1
        dest = self.cluster.episodes / f"ep{self.n:03d}"
        shutil.copytree(self.episode_root, dest, ignore=shutil.ignore_patterns("ground_truth"))
        return dest

    def live_workers(self) -> list[Worker]:
        return [w for w in self.cluster.workers if w.alive()]

    def keep_two_workers(self) -> None:
        while len(self.live_workers()) < 2:
            self.cluster.start_worker(wait_ready=False)

    def clean_durations(self, stages: list[Stage], timeout: float, runs: int = 2) -> dict[str, float]:
        """Runs of every stage without a kill: the shortest time each takes here (a warm worker: the first run in
        a process loads models), to place the kills inside the stage."""
        out: dict[str, float] = {}
        for _ in range(runs):
            episode, jobs = self.cluster.submit(self.folder(), stages, OPTIONS)
            pipeline = self.cluster.wait(episode.pipeline_job_id, TERMINAL, timeout)
            if pipeline.state != JobState.SUCCEEDED:
                raise RuntimeError(f"the clean run did not succeed: {pipeline}")
            for job in jobs[1:]:
                job = self.cluster.repo.get_job(job.id)
                took = (job.finished_at - job.started_at).total_seconds()
                out[job.stage.value] = min(out.get(job.stage.value, took), took)
        return out

    def kill_round(self, stage: Stage, duration_s: float, timeout: float) -> dict:
        self.keep_two_workers()
        episode, jobs = self.cluster.submit(self.folder(), stages_for(stage), OPTIONS)
        target = jobs[-1]
        self.cluster.wait_running(target.id, timeout)
        delay = self.rng.uniform(0.05, 0.9) * duration_s
        time.sleep(delay)
        victim = self.cluster.holder_of(target.id)
        killed = victim is not None and self.cluster.repo.get_job(target.id).state == JobState.RUNNING
        if killed:
            victim.kill()
        killed_at = time.time()
        self.keep_two_workers()
        job = self.cluster.wait(target.id, TERMINAL, timeout)
        recovery = time.time() - killed_at
        pipeline = self.cluster.wait(episode.pipeline_job_id, TERMINAL, 30)
        leftovers = self.cluster.leftovers(episode)
        took = (job.finished_at - job.started_at).total_seconds() if job.finished_at and job.started_at else None
        return {"stage": stage.value, "kill_after_s": round(delay, 1), "killed": killed, "took_s": took, "state": job.state.value,
                "pipeline": pipeline.state.value, "attempts": job.attempts, "recovery_s": round(recovery, 1),
                "clean_artifacts": leftovers == {"unlisted": [], "missing": []}, "leftovers": leftovers,
                "error": job.error.model_dump() if job.error else None}

    def redis_round(self, duration_s: float, timeout: float, down_s: float) -> dict:
        self.keep_two_workers()
        episode, jobs = self.cluster.submit(self.folder(), [Stage.SFM], OPTIONS)
        self.cluster.wait_running(jobs[-1].id, timeout)
        delay = self.rng.uniform(0.05, 0.8) * duration_s
        time.sleep(delay)
        self.cluster.redis.restart(down_s)
        job = self.cluster.wait(jobs[-1].id, TERMINAL, timeout)
        repo = self.cluster.repo
        records_kept = (repo.get_episode(episode.id).model_dump() == episode.model_dump()
                        and [j.id for j in repo.list_jobs(episode.id)[0]] == [j.id for j in jobs])
        return {"stage": "redis", "restart_after_s": round(delay, 1), "down_s": down_s, "state": job.state.value,
                "attempts": job.attempts, "records_kept": records_kept,
                "clean_artifacts": self.cluster.leftovers(episode) == {"unlisted": [], "missing": []}}


def summarise(rows: list[dict], left_running: int) -> list[dict]:
    table = []
    for name in [s.value for s in STAGE_ORDER] + ["redis"]:
        group = [r for r in rows if r["stage"] == name]
        if not group:
            continue
        ok = [r for r in group if r["state"] == "succeeded" and r["clean_artifacts"]
              and r.get("records_kept", True)]
        recovery = [r["recovery_s"] for r in group if r.get("killed")]
        table.append({"case": f"SIGKILL mid-{name}" if name != "redis" else "Redis restart mid-sfm",
                      "rounds": len(group), "killed": sum(r.get("killed", True) for r in group),
                      "completed": len(ok), "attempts": sorted({r["attempts"] for r in group}),
                      "recovery_p50_s": round(statistics.median(recovery), 1) if recovery else None,
                      "recovery_max_s": max(recovery) if recovery else None,
                      "partial_or_duplicate": sum(not r["clean_artifacts"] for r in group),
                      "left_running": left_running})
    return table


def print_table(table: list[dict]) -> None:
    cols = ["case", "rounds", "killed", "completed", "attempts", "recovery_p50_s", "recovery_max_s",
            "partial_or_duplicate", "left_running"]
    widths = {c: max(len(c), *(len(str(r[c])) for r in table)) for c in cols}
    print(" | ".join(c.ljust(widths[c]) for c in cols))
    print("-+-".join("-" * widths[c] for c in cols))
    for r in table:
        print(" | ".join(str(r[c]).ljust(widths[c]) for c in cols))


def parse_kills(text: str, stages: list[Stage]) -> dict[Stage, int]:
    if "=" not in text:
        return {s: int(text) for s in stages}
    given = {Stage(k): int(v) for k, v in (part.split("=") for part in text.split(","))}
    return {s: given.get(s, 0) for s in stages}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kills", default="20", help="SIGKILL rounds per stage: N, or per stage: sfm=20,nerf=5")
    parser.add_argument("--redis-restarts", type=int, default=5)
    parser.add_argument("--redis-down-s", type=float, default=7.0)
    parser.add_argument("--stages", default="sfm,nerf,humans")
    parser.add_argument("--lease-ttl-s", type=int, default=6)
    parser.add_argument("--visibility-timeout-s", type=int, default=8)
    parser.add_argument("--job-timeout-s", type=float, default=600)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--root", default=None, help="work folder (default: a temporary one, removed after)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    stages = [Stage(s) for s in args.stages.split(",") if s]
    kills = parse_kills(args.kills, stages)

    root = Path(args.root) if args.root else Path(tempfile.mkdtemp(prefix="sitcoms3d-soak-"))
    t0 = time.time()
    episode = generate_episode(root / "source_episode", SMALL_EPISODE)
    rows: list[dict] = []
    with Cluster(root / "cluster", lease_ttl_s=args.lease_ttl_s, visibility_timeout_s=args.visibility_timeout_s,
                 max_job_attempts=5) as cluster:
        soak = Soak(cluster, episode.root, args.seed)
        soak.keep_two_workers()
        durations = soak.clean_durations(sorted({s for st in stages for s in stages_for(st)}, key=STAGE_ORDER.index),
                                         args.job_timeout_s)
        print(f"clean stage durations (s): {durations}", flush=True)
        for stage in stages:
            for i in range(kills[stage]):
                row = soak.kill_round(stage, durations[stage.value], args.job_timeout_s)
                rows.append(row)
                if not row["killed"] and row.get("took_s"):
                    durations[stage.value] = min(durations[stage.value], row["took_s"])
                print(f"{stage.value} {i + 1}/{kills[stage]}: {row['state']} attempts={row['attempts']} "
                      f"killed={row['killed']} recovery={row['recovery_s']} s clean={row['clean_artifacts']}",
                      flush=True)
        for i in range(args.redis_restarts):
            row = soak.redis_round(durations["sfm"], args.job_timeout_s, args.redis_down_s)
            rows.append(row)
            print(f"redis {i + 1}/{args.redis_restarts}: {row['state']} attempts={row['attempts']} "
                  f"records_kept={row['records_kept']}", flush=True)
        left_running = len(cluster.repo.running_job_ids())
        # what killed jobs leave outside the store's listing (sweeping them is the cleanup's job, not delivery's)
        leftover_files = {"store_part_files": len(list(cluster.store_root.rglob("*.part"))),
                          "scratch_folders": len(list(cluster.work.glob("sitcoms3d-job-*")))}
    table = summarise(rows, left_running)
    print()
    print_table(table)
    print(f"left outside the store's listing: {leftover_files}")
    write_result({"table": table, "rows": rows, "leftover_files": leftover_files, "clean_durations_s": durations, "wall_s": round(time.time() - t0, 1),
                  "settings": {"lease_ttl_s": args.lease_ttl_s, "visibility_timeout_s": args.visibility_timeout_s,
                               "kills": {k.value: v for k, v in kills.items()}, "redis_restarts": args.redis_restarts, "seed": args.seed}},
                 args.out, "soak")
    if not args.root:
        shutil.rmtree(root, ignore_errors=True)
    return 0 if all(r["completed"] == r["rounds"] and r["left_running"] == 0 for r in table) else 1


if __name__ == "__main__":
    raise SystemExit(main())
