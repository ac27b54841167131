"""Speed of the humans stage's own 2D front end per frame on this CPU: what the stage runs on each decoded frame
(`KeypointDetector.detect`, then the face check), wall and CPU time (process_time, less sensitive to other
processes on a shared machine), with its parts (person boxes, BlazePose crops, peel passes, person-mask check,
face check).

Frames: the six-people frames of bench/humans/keypoints.py (two panoptic_5view views of one instant stacked:
1920x2160, 6 people), with --panoptic the 25 panoptic_5view images (1920x1080, 3 people) and, with --demo DIR, the first --demo-frames frames of a demo's or generated episode (truth
order). Rows (keypoint option overrides) run interleaved frame by frame, each with its own detector, so a change in
the machine's load falls on every row alike; report ratios between rows of one run, with the load average.

    python bench/humans/keypoint_speed.py [--demo DIR] [--rows defaults,...] [--rounds 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from bench.humans.keypoints import six_people_frames
from bench.humans.panoptic import CAMERAS, DEMO, INSTANTS
from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.sources import DetectionTiming, KeypointDetector
from services.persons.face import FaceCheck
from shared.contracts.synthetic_truth import SyntheticTruth

ROWS: dict[str, dict] = {
    "defaults": {},
    "no peel passes": {"peel_passes": 0},
    "no whole-frame pass (peel only)": {"blazepose_boxes": False},
    "no person-mask check": {"min_mask_share": 0.0},
}
PARTS = ("boxes_s", "peel_s", "mask_check_s")


def panoptic_frames() -> list[tuple[str, np.ndarray]]:
    out = []
    for cam in CAMERAS:
        for inst in INSTANTS:
            bgr = cv2.imread(str(DEMO / cam / f"{cam}_{inst}.jpg"))
            out.append((f"{cam}/{inst}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    return out


def demo_frames(demo: Path, n: int) -> list[tuple[str, np.ndarray]]:
    """The first `n` frames of DIR/episode in truth order (DIR: a demo's or `sitcoms3d generate` output)."""
    truth = SyntheticTruth.model_validate_json((demo / "truth" / "truth.json").read_text())
    out = []
    for frame in truth.frames[:n]:
        bgr = cv2.imread(str(demo / "episode" / frame.image_name))
        if bgr is None:
            raise SystemExit(f"frame {frame.image_name} not found under {demo / 'episode'}")
        out.append((frame.image_name, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    return out


class Row:
    """One row's detector and face check, timed per frame."""

    def __init__(self, name: str, overrides: dict, threads: int) -> None:
        self.name = name
        conf = KeypointsConfig.model_validate({**overrides, "detector": {"num_threads": threads}})
        self.timing = DetectionTiming()
        self.detector = KeypointDetector(conf, self.timing)
        self.faces = FaceCheck(conf.face, lambda message: print(f"{name}: {message}", file=sys.stderr))
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.people: list[int] = []

    def run(self, rgb: np.ndarray, name: str, record: bool = True) -> None:
        t0, c0 = time.perf_counter(), time.process_time()
        frame = self.faces.check(rgb, self.detector.detect(rgb, name))
        if record:
            self.wall.append(time.perf_counter() - t0)
            self.cpu.append(time.process_time() - c0)
            self.people.append(len(frame.people))

    def reset(self) -> None:
        self.timing = self.detector.timing = DetectionTiming()
        self.faces.seconds = 0.0
        self.wall, self.cpu, self.people = [], [], []

    def summary(self) -> dict:
        n = max(len(self.wall), 1)
        t = self.timing
        return {"frames": len(self.wall), "people": int(sum(self.people)),
                "wall_s_per_frame": float(np.mean(self.wall)), "wall_s_median": float(np.median(self.wall)),
                "cpu_s_per_frame": float(np.mean(self.cpu)),
                "parts_wall_s_per_frame": {**{p: getattr(t, p, float("nan")) / n for p in PARTS},
                                           "crops_s": (t.pose_s - getattr(t, "peel_s", 0.0) - getattr(t, "mask_check_s", 0.0)) / n,
                                           "face_s": self.faces.seconds / n},
                "timing": t.model_dump()}

    def close(self) -> None:
        self.detector.close()
        self.faces.close()


def run_set(rows: list[Row], frames: list[tuple[str, np.ndarray]], rounds: int) -> dict:
    for row in rows:
        row.run(frames[0][1], "warm-up", record=False)
        row.detector.new_sequence()
        row.reset()
    for _ in range(rounds):
        for name, rgb in frames:
            for row in rows:
                row.detector.new_sequence()  # frames of different instants: no left/right track between them
                row.run(rgb, name)
    return {row.name: row.summary() for row in rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=None, help="a demo's (or generated) output folder")
    ap.add_argument("--demo-frames", type=int, default=12)
    ap.add_argument("--panoptic", action="store_true", help="also the 25 panoptic_5view images")
    ap.add_argument("--no-six", action="store_true", help="leave out the six-people frames")
    ap.add_argument("--rows", default="defaults", help=f"comma-separated, of: {', '.join(ROWS)}")
    ap.add_argument("--rounds", type=int, default=2, help="passes over each frame set")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (the person-box detector)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    sets = {} if args.no_six else {"six people (1920x2160)": [(f"six/{k}", rgb) for k, rgb in enumerate(six_people_frames())]}
    if args.panoptic:
        sets["panoptic_5view (1920x1080)"] = panoptic_frames()
    if args.demo is not None:
        sets[f"{args.demo.name} (first {args.demo_frames})"] = demo_frames(args.demo, args.demo_frames)
    result: dict = {"load_before": os.getloadavg(), "sets": {}}
    rows = [Row(name, ROWS[name], args.threads) for name in args.rows.split(",")]
    try:
        for set_name, frames in sets.items():
            result["sets"][set_name] = run_set(rows, frames, args.rounds)
    finally:
        for row in rows:
            row.close()
    result["load_after"] = os.getloadavg()
    result["args"] = {k: str(v) for k, v in vars(args).items()}
    print(f"load average before {result['load_before']}, after {result['load_after']}")
    for set_name, by_row in result["sets"].items():
        print(f"\n{set_name:<34}{'people':>8}{'wall s':>8}{'cpu s':>8}   parts (wall s/frame)")
        for name, r in by_row.items():
            parts = " ".join(f"{k.removesuffix('_s')} {v:.3f}" for k, v in r["parts_wall_s_per_frame"].items())
            print(f"{name:<34}{r['people']:>8}{r['wall_s_per_frame']:>8.3f}{r['cpu_s_per_frame']:>8.3f}   {parts}")
    print(json.dumps({s: {n: r["cpu_s_per_frame"] for n, r in v.items()} for s, v in result["sets"].items()}))
    write_result(result, args.out, "humans_keypoint_speed")


if __name__ == "__main__":
    main()
