"""Speed of the humans stage's own 2D front end per frame on this CPU: what the stage runs on each decoded frame
(`KeypointDetector.detect`, then the face check), wall and CPU time (process_time, less sensitive to other
processes on a shared machine), with its parts (person boxes, BlazePose crops, tiles, peel passes, person-mask check,
face check).

Frames: the six-people frames of bench/humans/keypoints.py (two panoptic_5view views of one instant stacked:
1920x2160, 6 people), with --panoptic the 25 panoptic_5view images (1920x1080, 3 people) and, with --demo DIR, the first --demo-frames frames of a demo's or generated episode (truth
order). Rows (keypoint option overrides) run interleaved frame by frame, each with its own detector, so a change in
the machine's load falls on every row alike; report ratios between rows of one run, with the load average.

With --stage-path, the throughput of the stage's own keypoint step (services.humans.inputs.episode_keypoints: frames
read from the store, detected, left/right checked, face checked, track gaps filled) for each `humans.keypoints.workers`
count of --workers, the counts taking turns round by round: on the six-people frames (stored as PNG in a scratch store,
one shot each) and, with --demo, the demo's first --stage-frames stored frames (its result folder is the store), wall
and CPU time per frame, and whether every count's keypoints equal the first's.

    python bench/humans/keypoint_speed.py [--demo DIR] [--rows defaults,...] [--rounds 2] [--out FILE]
    python bench/humans/keypoint_speed.py --stage-path --demo out/demo_default [--workers 1,2] [--rows ""]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from services.humans import inputs
from bench.humans.keypoints import six_people_frames
from bench.humans.panoptic import CAMERAS, DEMO, INSTANTS
from bench.humans.panoptic_detection import FRONT_END_ROWS
from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.sources import DetectionTiming, KeypointDetector
from services.persons.face import FaceCheck
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.stage_context import SilentContext
from shared.store.base import ObjectStore
from shared.store.local import LocalStore

# The detection benches' rows that take a timed part away (bench/humans/panoptic_detection.py), plus the peel passes.
ROWS: dict[str, dict] = {
    **{name: FRONT_END_ROWS[name] for name in ("defaults", "no blazepose tiles", "no border pass", "no person-mask check")},
    "no peel passes": {"peel_passes": 0},
    "no whole-frame pass (peel only)": {"blazepose_boxes": False},
}
PARTS = ("boxes_s", "tile_s", "peel_s", "mask_check_s", "border_s")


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
                "parts_wall_s_per_frame": {**{p: getattr(t, p) / n for p in PARTS},
                                           "crops_s": (t.pose_s - t.tile_s - t.peel_s - t.mask_check_s - t.border_s) / n,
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


def stored(frames: list[tuple[str, np.ndarray]], root: Path) -> tuple[ObjectStore, list[CameraFrame]]:
    """A scratch store holding `frames` as PNG, each frame its own shot (frames of different instants)."""
    store = LocalStore(root)
    cams = []
    for k, (name, rgb) in enumerate(frames):
        image = f"images/{name.replace('/', '_')}.png"
        store.put_bytes(keys.FRAMES_PREFIX + image, cv2.imencode(".png", rgb[..., ::-1])[1].tobytes())
        cams.append(CameraFrame(image_name=image, width=rgb.shape[1], height=rgb.shape[0], shot=f"s{k}"))
    return store, cams


def demo_store(demo: Path, n: int) -> tuple[ObjectStore, list[CameraFrame]]:
    """The demo's result folder as the store (only read), and its first `n` frames in the stage's order."""
    store = LocalStore(demo / "result")
    return store, inputs.episode_frames(store.get_model(keys.CAMERAS, CamerasFile))[:n]


def stage_path(store: ObjectStore, frames: list[CameraFrame], workers: list[int], rounds: int) -> dict:
    """`episode_keypoints` on the frames once per worker count and round, the counts taking turns (a change in the
    machine's load falls on each alike); wall and CPU time per frame, and whether the keypoints equal the first count's."""
    wall: dict[int, list[float]] = {w: [] for w in workers}
    cpu: dict[int, list[float]] = {w: [] for w in workers}
    found: dict[int, dict] = {}
    stage_timings: dict[int, dict] = {}
    warm = KeypointsConfig.model_validate({"workers": 1})  # the product's defaults otherwise
    inputs.episode_keypoints(warm, None, store, frames[:1], None, SilentContext())  # imports, first model loads
    for _ in range(rounds):
        for w in workers:
            conf = KeypointsConfig.model_validate({"workers": w})
            t0, c0 = time.perf_counter(), time.process_time()
            out, stage_timings[w] = inputs.episode_keypoints(conf, None, store, frames, None, SilentContext())
            wall[w].append(time.perf_counter() - t0)
            cpu[w].append(time.process_time() - c0)
            found[w] = {name: f.model_dump(mode="json") for name, f in out.items()}
    n = len(frames)
    rows = {}
    for w in workers:
        people = sum(len(f["people"]) for f in found[w].values())
        rows[f"workers {w}"] = {"frames": n, "people": people, "wall_s_per_frame": float(np.median(wall[w])) / n,
                                "cpu_s_per_frame": float(np.median(cpu[w])) / n, "walls_s": wall[w],
                                "same_keypoints_as_first": found[w] == found[workers[0]], "stage_timings_s": stage_timings[w]}
    base = rows[f"workers {workers[0]}"]["wall_s_per_frame"]
    for r in rows.values():
        r["wall_ratio_to_first"] = r["wall_s_per_frame"] / base
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--demo", type=Path, default=None, help="a demo's (or generated) output folder")
    ap.add_argument("--demo-frames", type=int, default=12)
    ap.add_argument("--panoptic", action="store_true", help="also the 25 panoptic_5view images")
    ap.add_argument("--no-six", action="store_true", help="leave out the six-people frames")
    ap.add_argument("--rows", default="defaults", help=f"comma-separated, of: {', '.join(ROWS)}")
    ap.add_argument("--rounds", type=int, default=2, help="passes over each frame set")
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (the person-box detector)")
    ap.add_argument("--stage-path", action="store_true", help="the stage's keypoint step per worker count (see above)")
    ap.add_argument("--workers", default="1,2", help="worker counts of --stage-path, comma-separated")
    ap.add_argument("--six-repeat", type=int, default=4, help="the six-people frames in --stage-path, times")
    ap.add_argument("--stage-frames", type=int, default=10**6, help="frames of --demo in --stage-path (default all)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    sets = {} if args.no_six else {"six people (1920x2160)": [(f"six/{k}", rgb) for k, rgb in enumerate(six_people_frames())]}
    if args.panoptic:
        sets["panoptic_5view (1920x1080)"] = panoptic_frames()
    if args.demo is not None:
        sets[f"{args.demo.name} (first {args.demo_frames})"] = demo_frames(args.demo, args.demo_frames)
    result: dict = {"load_before": os.getloadavg(), "sets": {}}
    rows = [Row(name, ROWS[name], args.threads) for name in args.rows.split(",") if name]
    try:
        for set_name, frames in sets.items() if rows else ():
            result["sets"][set_name] = run_set(rows, frames, args.rounds)
    finally:
        for row in rows:
            row.close()
    if args.stage_path:
        workers = [int(w) for w in args.workers.split(",")]
        with tempfile.TemporaryDirectory() as scratch:
            six = [(f"{name}/{k}", rgb) for k in range(args.six_repeat) for name, rgb in sets.get("six people (1920x2160)", [])]
            paths = {} if args.no_six else {f"six people x{args.six_repeat}, stage path": stored(six, Path(scratch))}
            if args.demo is not None:
                paths[f"{args.demo.name}, stage path"] = demo_store(args.demo, args.stage_frames)
            for set_name, (store, cams) in paths.items():
                result["sets"][set_name] = stage_path(store, cams, workers, args.rounds)
    result["load_after"] = os.getloadavg()
    result["args"] = {k: str(v) for k, v in vars(args).items()}
    print(f"load average before {result['load_before']}, after {result['load_after']}")
    for set_name, by_row in result["sets"].items():
        print(f"\n{set_name:<34}{'people':>8}{'wall s':>8}{'cpu s':>8}   parts (wall s/frame)")
        for name, r in by_row.items():
            if "parts_wall_s_per_frame" in r:
                extra = " ".join(f"{k.removesuffix('_s')} {v:.3f}" for k, v in r["parts_wall_s_per_frame"].items())
            else:
                extra = (f"wall x{r['wall_ratio_to_first']:.2f} of the first, same keypoints: "
                         f"{r['same_keypoints_as_first']}, {r['frames']} frames")
            print(f"{name:<34}{r['people']:>8}{r['wall_s_per_frame']:>8.3f}{r['cpu_s_per_frame']:>8.3f}   {extra}")
    print(json.dumps({s: {n: r["cpu_s_per_frame"] for n, r in v.items()} for s, v in result["sets"].items()}))
    write_result(result, args.out, "humans_keypoint_speed")


if __name__ == "__main__":
    main()
