"""The generated demo episode's density grid against the true depth of the set, trained quiet and beside one
competing CPU-bound process: a busy worker must give the same set (the stage trains to steps, not seconds).

A finished `sitcoms3d demo` folder is reused: its ingest and sfm output are linked into a fresh folder per
condition, the nerf stage is trained there from scratch with the demo's own options, and the grid is scored with
the demo's scorer (evaluation.episode.score_episode: median relative depth error against the renderer's true depth
of the set, every frame's camera).

    python -m bench.nerf.demo_load --demo out/demo [--conditions quiet,loaded] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from bench.common import write_result
from bench.nerf.competitor import competing_process
from evaluation.episode import score_episode
from services.pipeline.embedded import run_embedded
from shared.store.local import linked_copy
from shared.synthetic.sitcom.generate import load_truth

STAGE_OUTPUTS = ("nerf", "humans", "analytics")  # left out of the copy: the nerf stage runs again, alone


def train_and_score(demo: Path, work: Path, loaded: bool) -> dict:
    report = json.loads((demo / "demo_report.json").read_text())
    truth_path = demo / "truth" / "truth.json"
    linked_copy(demo / "result", work, leave_out=STAGE_OUTPUTS)
    t0 = time.perf_counter()
    with competing_process(loaded):
        run_embedded(demo / "episode", work, ["nerf"], options=report["options"], progress=False)
    seconds = time.perf_counter() - t0
    training = json.loads((work / "nerf" / "training.json").read_text())
    grid = score_episode(work, load_truth(truth_path), truth_path.parent).set_grid
    return {"condition": "loaded" if loaded else "quiet", "stage_seconds": seconds, "steps": training["steps"],
            "final_psnr": training["final_psnr"], "stopped_by": training["stopped_by"],
            "grid_median_relative_depth_error": None if grid is None else grid.median_relative_depth_error,
            "grid_frames": None if grid is None else grid.renders}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a finished `sitcoms3d demo --out` folder")
    ap.add_argument("--conditions", default="quiet,loaded")
    ap.add_argument("--out", default=None, help="results JSON (default bench/results/nerf_demo_load.json)")
    args = ap.parse_args(argv)
    if not (args.demo / "demo_report.json").is_file():
        ap.error(f"{args.demo} is not a finished demo folder (no demo_report.json)")
    rows = []
    with tempfile.TemporaryDirectory(prefix="sitcoms3d-demo-load-") as tmp:
        for cond in args.conditions.split(","):
            rows.append(train_and_score(args.demo, Path(tmp) / cond, cond == "loaded"))
            r = rows[-1]
            print(f"  {r['condition']:6s}: {r['steps']} steps in {r['stage_seconds']:.0f} s, PSNR {r['final_psnr']:.2f}, "
                  f"grid depth error {100 * r['grid_median_relative_depth_error']:.2f} % ({r['grid_frames']} frames)",
                  flush=True)
    print(f"\n{'condition':<10} {'stage s':>8} {'steps':>6} {'PSNR':>6} {'depth err %':>11}")
    for r in rows:
        print(f"{r['condition']:<10} {r['stage_seconds']:8.0f} {r['steps']:6d} {r['final_psnr']:6.2f} "
              f"{100 * r['grid_median_relative_depth_error']:11.2f}")
    write_result({"demo": str(args.demo), "rows": rows, "load_average_at_end": os.getloadavg()}, args.out,
                 "nerf_demo_load")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
