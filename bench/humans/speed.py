"""Speed of the human fitting on this CPU (one thread): multi-shot per candidate pair, monocular per
person-frame, on synthetic people (anny bodies with random poses) seen by two calibrated cameras.

* multi-shot: one shot change with M x N candidate pairs, fitted in one batch (calibrated mode);
* monocular: a batch of person-frames with the shape fixed (the stage's contextual fit), with and
  without a structure term (a floor density grid), and from scratch vs started from a neighbour's fit
  (how the stage propagates fits along a shot).
Each is timed after one warm-up call; the median of `--repeats` runs is reported.
Keypoint detection time per frame is measured on real frames by keypoints.py and, wall and CPU per part, by
keypoint_speed.py.

    python bench/humans/speed.py --out bench/results/humans_speed.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from evaluation.humans.synthetic import (
    look_at_camera,
    person_from_joints,
    random_bodies,
)
from services.humans.body.anny import AnnyBody, AnnyConfig
from services.humans.body.interface import BodyParams
from services.humans.cameras import Camera
from services.humans.fit import multishot
from services.humans.fit.config import MonocularConfig
from services.humans.fit.monocular import fit_monocular
from services.humans.fit.structure import StructureTerm
from shared.contracts.keypoints import PersonKeypoints
from shared.geometry.density_grid import DensityGrid


def look_at(eye, target) -> Camera:
    return look_at_camera(eye, target, focal=1400.0, size=(1920, 1080))


def bodies(model, n: int, seed: int) -> BodyParams:
    return random_bodies(model, n, seed, spread=1.5, depth_jitter=0.5)


def keypoints(cam: Camera, joints: np.ndarray, rng: np.random.Generator, noise_px: float) -> PersonKeypoints:
    return person_from_joints(cam, joints, np.full(len(joints), 0.9), noise_px, rng, score=0.9)


def timed(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    model = AnnyBody(AnnyConfig(cache_dir=Path(args.anny_cache) if args.anny_cache else None))
    rng = np.random.default_rng(0)
    cam_a, cam_b = look_at([0.0, -5.0, 1.5], [0.0, 0.0, 0.9]), look_at([4.0, -3.5, 1.7], [0.0, 0.0, 0.9])
    out: dict = {"multishot": [], "monocular": []}
    for n in [int(x) for x in args.people.split(",")]:
        truth = bodies(model, n, seed=n)
        joints = model(truth).joints.double().numpy()
        pa = [keypoints(cam_a, j, rng, args.noise_px) for j in joints]
        pb = [keypoints(cam_b, j, rng, args.noise_px) for j in joints[::-1]]
        s = timed(lambda pa=pa, pb=pb: multishot.fit_shot_change(model, cam_a, pa, cam_b, pb), args.repeats)
        out["multishot"].append({"people": n, "pairs": n * n, "seconds": s, "seconds_per_pair": s / (n * n)})
        print(json.dumps(out["multishot"][-1]), flush=True)
    grid = DensityGrid.from_box(np.array([-3.0, -3.0, -0.3]), np.array([3.0, 3.0, 2.2]), 0.05)
    z = grid.voxel_centers_world()[:, 2].reshape(grid.sigma.shape)
    floor = StructureTerm(DensityGrid.create(np.where(z < 0, 200.0, 0.0), grid.world_to_grid))
    n = args.batch
    truth = bodies(model, n, seed=7)
    joints = model(truth).joints.double().numpy()
    people = [keypoints(cam_a, j, rng, args.noise_px) for j in joints]
    near = truth.detach()
    near.transl = near.transl + 0.03
    for name, structure, init in (("from scratch", None, None), ("from scratch + structure", floor, None),
                                  ("from a neighbour's fit", None, near), ("from a neighbour's fit + structure", floor, near)):
        s = timed(lambda structure=structure, init=init: fit_monocular(model, [cam_a] * n, people, truth.shape, MonocularConfig(),
                                                                       structure=structure, init=init),
                  args.repeats)
        out["monocular"].append({"variant": name, "person_frames": n, "seconds": s, "seconds_per_person_frame": s / n})
        print(json.dumps(out["monocular"][-1]), flush=True)
    return out


def print_table(result: dict) -> None:
    print(f"\n{'multi-shot (calibrated, one batch)':<40}{'pairs':>6}{'s total':>9}{'s/pair':>8}")
    for r in result["multishot"]:
        print(f"{str(r['people']) + ' x ' + str(r['people']) + ' people':<40}{r['pairs']:>6}{r['seconds']:>9.2f}{r['seconds_per_pair']:>8.3f}")
    print(f"\n{'monocular (shape fixed)':<40}{'n':>6}{'s total':>9}{'s/person-frame':>16}")
    for r in result["monocular"]:
        print(f"{r['variant']:<40}{r['person_frames']:>6}{r['seconds']:>9.2f}{r['seconds_per_person_frame']:>16.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--people", default="1,2,4,6", help="people per shot side (M = N)")
    ap.add_argument("--batch", type=int, default=32, help="monocular person-frames per batch")
    ap.add_argument("--noise-px", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--anny-cache", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    result = run(args)
    result["args"] = vars(args)
    print_table(result)
    write_result(result, args.out, "humans_speed")


if __name__ == "__main__":
    main()
