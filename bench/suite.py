"""The benchmarks of bench/ as one suite: what `sitcoms3d report` runs beside the generated episode.

Each benchmark runs as its own process (`python -m bench.X ...`, the command the README gives, with smaller
settings under --quick), with a time limit, writing its JSON into the suite's folder; its printed table is kept.
A benchmark whose reference data is not in ../shared/data is skipped, saying so; one that fails or runs out of
time is recorded as such and the suite goes on.

    python -m bench.suite --out out/benches [--quick] [--demo out/demo] [--only keypoints,h36m]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict

from bench.common import SHARED_DATA

REPO = Path(__file__).resolve().parents[1]
TABLE_LINES = 40  # the tail of a benchmark's output kept as its table
# (seconds per benchmark, seconds for the whole suite): quick keeps `sitcoms3d report --quick` within 15 minutes
# beside the quick episode and its ablations (about 2 minutes on a quiet 2-core machine); the cheap ones run first
QUICK_LIMITS = (240.0, 660.0)
FULL_LIMITS = (3600.0, 6 * 3600.0)


class BenchSpec(BaseModel):
    """One benchmark: its module, what it measures, the data it reads, its arguments in full and quick form.
    Arguments may name {json} (its results file), {work} (its scratch folder), {demo} (a finished demo) and
    {data} (../shared/data)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    module: str
    what: str
    data: tuple[str, ...] = ()  # under ../shared/data
    needs_demo: bool = False
    full: tuple[str, ...] = ()
    quick: tuple[str, ...] = ()


class BenchRun(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str
    what: str
    command: str
    status: Literal["ok", "failed", "skipped", "timed_out"]
    reason: str | None = None
    seconds: float = 0.0
    table: str = ""
    results: dict | None = None  # the benchmark's own JSON


SUITE: tuple[BenchSpec, ...] = (
    BenchSpec(name="panoptic_detection", module="bench.humans.panoptic_detection", data=("panoptic_5view",),
              what="2D front end on Panoptic 5-view: recall of people at least half visible, keypoints on their own person",
              full=("--out", "{json}"), quick=("--rows", "defaults", "--out", "{json}")),
    BenchSpec(name="h36m", module="bench.humans.h36m", data=("h36m_coco_shelf",),
              what="monocular fits with the known camera on 4 Human3.6M frames (MPJPE, depth error)",
              full=("--out", "{json}"), quick=("--support", "floor", "--out", "{json}")),
    BenchSpec(name="analytics_speed", module="bench.apps.analytics_speed", needs_demo=True,
              what="gaze and analytics of a 1000-frame humans.json (the demo's frames repeated, their images in the "
                   "store for the face detector, as a worker has them)",
              full=("--result", "{demo}/result", "--with-frames", "--out", "{json}"),
              quick=("--result", "{demo}/result", "--with-frames", "--out", "{json}")),
    BenchSpec(name="editing", module="bench.apps.editing", needs_demo=True,
              what="person removal (PSNR in the hole, Telea beside) and object insertion (IoU) on the demo",
              full=("--demo", "{demo}", "--work", "{work}/editing", "--out", "{json}"),
              quick=("--demo", "{demo}", "--work", "{work}/editing", "--frames", "2", "--speed-frames", "1",
                     "--out", "{json}")),
    BenchSpec(name="sfm_fox", module="bench.sfm.benchmark", data=("fox",),
              what="SfM on real photos (fox): our stage's camera errors against the reference cameras",
              full=("--skip-synthetic", "--out", "{json}"),
              quick=("--skip-plain", "--skip-synthetic", "--preset", "quick", "--scale", "0.25", "--out", "{json}")),
    BenchSpec(name="keypoints", module="bench.humans.keypoints", data=("pose2sim_lab", "panoptic_5view"),
              what="2D front end: people found, joint error against OpenPose, seconds per frame",
              full=("--out", "{json}"), quick=("--frames", "2", "--out", "{json}")),
    BenchSpec(name="nerf_fox", module="bench.nerf.fox", data=("fox",),
              what="NeRF-W on fox: held-out PSNR/SSIM (appearance protocol), steps and time; with our SfM cameras "
                   "(quick: the data set's reference cameras, so that no second SfM runs)",
              full=("--own-sfm", "{work}/fox_sfm", "--skip-baseline", "--out", "{json}"),
              quick=("--cameras-from-transforms", "{data}/fox/data/nerf/fox/transforms.json", "--skip-baseline",
                     "--steps", "300", "--downscale", "8", "--budget-s", "120", "--curve-points", "3",
                     "--appearance-steps", "10", "--work-dir", "{work}", "--out", "{json}")),
    BenchSpec(name="pose2sim", module="bench.humans.pose2sim", data=("pose2sim_lab",),
              what="calibrated two-view fits (own detector) against the 4-camera reference, per camera pair",
              full=("--out", "{json}", "--detections", "{work}/pose2sim_detections.json"),
              quick=("--frames", "2", "--modes", "calibrated", "--monocular", "", "--out", "{json}")),
    BenchSpec(name="panoptic_reid", module="bench.humans.panoptic", data=("panoptic_5view",),
              what="re-identification across same-instant camera pairs on Panoptic 5-view",
              full=("--out", "{json}"), quick=("--no-monocular", "--out", "{json}")),
)


def missing_data(spec: BenchSpec, shared_data: Path = SHARED_DATA) -> str | None:
    absent = [d for d in spec.data if not (shared_data / d).exists()]
    return f"{', '.join(str(shared_data / d) for d in absent)} not present" if absent else None


def bench_command(spec: BenchSpec, quick: bool, json_path: Path, work: Path, demo: Path | None) -> list[str]:
    values = {"json": str(json_path), "work": str(work), "demo": str(demo) if demo else "", "data": str(SHARED_DATA)}
    return [sys.executable, "-m", spec.module, *(a.format(**values) for a in (spec.quick if quick else spec.full))]


def run_bench(spec: BenchSpec, out_dir: Path, quick: bool, demo: Path | None, timeout_s: float) -> BenchRun:
    json_path, work = out_dir / f"{spec.name}.json", out_dir / "work" / spec.name
    command = bench_command(spec, quick, json_path, work, demo)
    shown = " ".join(c if c else "''" for c in [f"python -m {spec.module}", *command[3:]])
    base = {"name": spec.name, "what": spec.what, "command": shown}
    reason = missing_data(spec) or (None if not spec.needs_demo or (demo and (demo / "result").is_dir())
                                    else "no finished demo folder to read")
    if reason:
        return BenchRun(**base, status="skipped", reason=reason)
    work.mkdir(parents=True, exist_ok=True)
    json_path.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    t0 = time.perf_counter()
    # its own session: on a timeout the benchmark's own children (SfM runs, workers) go with it
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, _ = proc.communicate()
        return BenchRun(**base, status="timed_out", reason=f"not finished in {timeout_s:.0f} s",
                        seconds=time.perf_counter() - t0, table=_tail(stdout))
    seconds = time.perf_counter() - t0
    try:
        results = json.loads(json_path.read_text()) if json_path.is_file() else None
    except (OSError, ValueError) as e:
        results, stderr = None, f"{stderr}\nits results file {json_path} does not read as JSON: {e}"
    if proc.returncode != 0 or not isinstance(results, dict):
        err = _tail(stderr, 8) or f"exit code {proc.returncode}, no results file"
        return BenchRun(**base, status="failed", reason=err, seconds=seconds, table=_tail(stdout))
    return BenchRun(**base, status="ok", seconds=seconds, table=_tail(stdout), results=results)


def _tail(text: str, lines: int = TABLE_LINES) -> str:
    kept = [ln.rstrip() for ln in text.splitlines() if ln.strip() and not ln.startswith("wrote ")]
    return "\n".join(kept[-lines:])


def run_suite(out_dir: Path, quick: bool = False, demo: Path | None = None, only: set[str] | None = None,
              timeout_s: float | None = None, budget_s: float | None = None, progress: bool = True,
              suite: tuple[BenchSpec, ...] = SUITE) -> list[BenchRun]:
    """Every benchmark of `suite` (or those named in `only`), one after the other, each within `timeout_s` and
    all within `budget_s` (defaults: QUICK_LIMITS / FULL_LIMITS); once the budget is spent the rest are skipped,
    saying so. Writes suite.json beside the benchmarks' own JSON."""
    unknown = (only or set()) - {s.name for s in suite}
    if unknown:
        raise ValueError(f"unknown benchmarks {sorted(unknown)}; the suite has {[s.name for s in suite]}")
    out_dir.mkdir(parents=True, exist_ok=True)
    each, budget = QUICK_LIMITS if quick else FULL_LIMITS
    each, budget = timeout_s or each, budget_s or budget
    started = time.perf_counter()
    runs = []
    for spec in suite:
        if only and spec.name not in only:
            continue
        left = budget - (time.perf_counter() - started)
        if left < 30.0:
            runs.append(BenchRun(name=spec.name, what=spec.what, command=f"python -m {spec.module}", status="skipped",
                                 reason=f"the suite's {budget:.0f} s budget is spent"))
            continue
        if progress:
            print(f"benchmark {spec.name}: {spec.what}", flush=True)
        run = run_bench(spec, out_dir, quick, demo, min(each, left))
        if progress:
            print(f"  {run.status} in {run.seconds:.0f} s" + (f": {run.reason}" if run.reason else ""), flush=True)
        runs.append(run)
    (out_dir / "suite.json").write_text(json.dumps([r.model_dump(mode="json") for r in runs], indent=1))
    return runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results" / "suite")
    ap.add_argument("--quick", action="store_true", help="the smaller settings `sitcoms3d report --quick` uses")
    ap.add_argument("--demo", type=Path, default=None, help="a finished demo folder (for the application benches)")
    ap.add_argument("--only", default="", help=f"comma-separated, of: {', '.join(s.name for s in SUITE)}")
    ap.add_argument("--timeout-s", type=float, default=None, help=f"per benchmark (default {QUICK_LIMITS[0]:.0f} s "
                    f"quick, {FULL_LIMITS[0]:.0f} s full)")
    ap.add_argument("--budget-s", type=float, default=None, help=f"for the whole suite (default {QUICK_LIMITS[1]:.0f} "
                    f"s quick, {FULL_LIMITS[1]:.0f} s full); the benchmarks left when it is spent are skipped")
    args = ap.parse_args(argv)
    runs = run_suite(args.out, args.quick, args.demo, {n for n in args.only.split(",") if n} or None, args.timeout_s,
                     args.budget_s)
    print(f"\n{'benchmark':<20} {'status':<10} {'seconds':>8}  reason")
    for r in runs:
        print(f"{r.name:<20} {r.status:<10} {r.seconds:>8.0f}  {r.reason or ''}")
    print(f"wrote {args.out / 'suite.json'}")
    return 0 if all(r.status in ("ok", "skipped") for r in runs) else 1


if __name__ == "__main__":
    sys.exit(main())
