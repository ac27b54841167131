"""The orbit video's cost beside the training it follows (issues 13 and 16: <= 10 % of training at the defaults).

Takes a finished nerf stage's output (`sitcoms3d run ... --stages nerf --out RUN`), reads its training time and the
renders it recorded (nerf/training.json), and renders the orbit again from its checkpoint at each asked size
(default: the stage's defaults, NerfStageConfig), with the stage's function and thread count, so sizes can be
compared side by side on one model in one run.

    python -m bench.nerf.orbit_share RUN [--sizes 24x128,20x112] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import torch

from bench.common import write_result
from services.nerf.config import NerfStageConfig
from services.nerf.export import render_orbit_video
from services.nerf.trainer import load_model
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile

GOAL_SHARE = 0.10


def parse_sizes(text: str | None) -> list[tuple[int, int]]:
    if not text:
        conf = NerfStageConfig()
        return [(conf.video_frames, conf.video_width)]
    sizes = []
    for item in text.split(","):
        frames, width = item.lower().split("x")
        sizes.append((int(frames), int(width)))
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a run folder holding nerf/ and cameras.json")
    ap.add_argument("--sizes", default=None, help="FRAMESxWIDTH,... (default: the stage's defaults)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    training = json.loads((args.run / keys.NERF_TRAINING).read_text())
    train_s = float(training["train_seconds"])
    recorded = training.get("renders", {})
    model, _ = load_model(args.run / keys.NERF_CHECKPOINT, "cpu")
    cameras = CamerasFile.model_validate_json((args.run / keys.CAMERAS).read_text())
    torch.set_num_threads(int(recorded.get("threads", 1)))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for frames, width in parse_sizes(args.sizes):
            t0 = time.perf_counter()
            render_orbit_video(model, cameras, Path(tmp) / "orbit.mp4", frames, width)
            seconds = time.perf_counter() - t0
            rows.append({"frames": frames, "width": width, "seconds": seconds, "share": seconds / train_s})
    print(f"training: {training['steps']} steps in {train_s:.1f} s; the stage recorded the orbit "
          f"({recorded.get('orbit_frames')} frames, {recorded.get('orbit_size')}) at {recorded.get('orbit_seconds', 0):.1f} s"
          f" = {recorded.get('orbit_seconds', 0) / train_s:.1%}, held-out renders {recorded.get('heldout_seconds', 0):.1f} s")
    print("frames  width   orbit s   share of training   goal <= 10 %")
    for r in rows:
        print(f"{r['frames']:6d} {r['width']:6d} {r['seconds']:9.1f} {r['share']:12.1%}        "
              f"{'met' if r['share'] <= GOAL_SHARE else 'NOT met'}")
    write_result({"run": str(args.run), "train_s": train_s, "steps": training["steps"], "recorded": recorded,
                  "rows": rows, "load_average": os.getloadavg()}, args.out, "nerf_orbit_share")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
