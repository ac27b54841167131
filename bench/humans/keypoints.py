"""Benchmark the 2D keypoint detection of the humans stage: person boxes, then BlazePose per box.

Box sources compared: the SSDLite person detector alone, and the detector plus the box of the one
person BlazePose finds on the whole frame (added when no detector box overlaps it), whose keypoints
are either the whole-frame landmarks themselves (the stage's default) or BlazePose re-run on a crop
around them.

* pose2sim_lab: frames decoded from the 4 videos at `--frames` instants each (one person). A frame
  counts as found when a detection has PCK@0.5 >= 0.5 against the OpenPose BODY_25B detection of that
  frame (torso-diameter reference, joints OpenPose sees with confidence > 0.3). Also the median joint
  error (px) of the found detections against OpenPose.
* panoptic_5view: the 25 images (5 cameras x 5 instants, three people, often cut by the frame edge):
  detections per image for each box source (no 2D truth there; see panoptic.py for verified counts).
Time per frame is the whole keypoint step (boxes + BlazePose on each box) on this CPU, one thread.

    python bench/humans/keypoints.py --out bench/results/humans_keypoints.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from evaluation.humans import metrics  # noqa: E402
from services.humans.keypoints.config import KeypointsConfig  # noqa: E402
from services.humans.keypoints.sources import DetectionTiming, KeypointDetector  # noqa: E402
from shared.contracts.keypoints import PersonKeypoints  # noqa: E402
from services.humans.keypoints.io import parse_openpose  # noqa: E402
from bench.common import write_result

DATA = Path(__file__).resolve().parents[3] / "shared" / "data"
POSE2SIM_TRIAL = DATA / "pose2sim_lab/Pose2Sim/S00_Demo_Session/S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial"
PANOPTIC = DATA / "panoptic_5view/tests/data/panoptic_body3d/demo"


def pose2sim_frames(n: int) -> list[tuple[str, np.ndarray, PersonKeypoints]]:
    out = []
    for cam in range(1, 5):
        cap = cv2.VideoCapture(str(POSE2SIM_TRIAL / "videos" / f"cam{cam:02d}.mp4"))
        wanted = set(np.linspace(0, 99, n).round().astype(int).tolist())
        index = 0
        while wanted:
            ok, bgr = cap.read()
            if not ok:
                break
            if index in wanted:
                wanted.discard(index)
                ref = parse_openpose(POSE2SIM_TRIAL / "pose" / f"cam{cam:02d}_json" / f"cam{cam:02d}.{index:04d}.json")
                if ref.people:
                    person = max(ref.people, key=lambda p: p.box.height)
                    out.append((f"cam{cam:02d}/{index:04d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), person))
            index += 1
        cap.release()
    return out


def six_people_frames() -> list[np.ndarray]:
    """Two panoptic views of one instant (3 people each) stacked into one 1920x2160 frame: 6 people."""
    out = []
    for inst in ("00004500", "00005514", "00006859", "00009348", "00013007"):
        views = [cv2.imread(str(PANOPTIC / cam / f"{cam}_{inst}.jpg")) for cam in ("00_12", "00_13")]
        out.append(cv2.cvtColor(np.vstack(views), cv2.COLOR_BGR2RGB))
    return out


def score(found: list[PersonKeypoints], ref: PersonKeypoints) -> tuple[bool, float | None]:
    conf = np.where(ref.conf() > 0.3, 1.0, 0.0)
    best, best_err = 0.0, None
    for p in found:
        both = conf * (p.conf() > 0)
        acc, n = metrics.pck(np.where(both[:, None] > 0, p.xy(), 1e9)[None], ref.xy()[None], conf[None], 0.5)
        if n and acc > best:
            best = acc
            best_err = float(np.median(np.linalg.norm(p.xy() - ref.xy(), axis=-1)[both > 0]))
    return best >= 0.5, best_err


def run(args: argparse.Namespace) -> dict:
    cv2.setNumThreads(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    sources = {
        "detector": KeypointsConfig(blazepose_boxes=False),
        "detector+blazepose": KeypointsConfig(),  # the stage default: whole-frame landmarks for the added box
        "detector+blazepose, crop": KeypointsConfig(blazepose_box_keypoints="crop"),
        "YOLOv8 boxes (opt-in)": KeypointsConfig(box_detector="yolov8"),
        "no person-mask check": KeypointsConfig(min_mask_share=0.0),
        # The front end before masked crops, crop retries, candidate boxes, peel passes and the left/right
        # check: the same boxes and BlazePose, for the side-by-side time ratio.
        "before (one plain crop)": KeypointsConfig(
            candidate_score_threshold=None, peel_passes=0, min_mask_share=0.0, laterality={"track": False, "facing": False},
            blazepose={"mask_others": False, "crop_margins": [0.15], "regrow_outside_share": 1.0, "min_inside_share": 0.0}),
    }
    if args.sources:
        sources = {name: sources[name] for name in args.sources.split(",")}
    result: dict = {"pose2sim": {}, "panoptic": {}, "six_people": {}}
    frames = pose2sim_frames(args.frames) if POSE2SIM_TRIAL.is_dir() else []
    panoptic = sorted(PANOPTIC.glob("*/*.jpg")) if PANOPTIC.is_dir() else []
    for name, conf in sources.items():
        conf = conf.model_copy(update={"detector": conf.detector.model_copy(update={"num_threads": args.threads}),
                                       "yolo": conf.yolo.model_copy(update={"num_threads": args.threads})})
        with KeypointDetector(conf) as kd:
            kd.detect(frames[0][1] if frames else np.zeros((64, 64, 3), np.uint8), "warm-up")
            kd.timing = DetectionTiming()
            rows = []
            for key, rgb, ref in frames:
                t0 = time.perf_counter()
                kf = kd.detect(rgb, key)
                ok, err = score(kf.people, ref)
                rows.append({"frame": key, "found": ok, "median_px": err, "detections": len(kf.people),
                             "seconds": time.perf_counter() - t0})
            t = kd.timing
            result["pose2sim"][name] = {
                "frames": len(rows), "found": sum(r["found"] for r in rows),
                "median_px": float(np.median([r["median_px"] for r in rows if r["median_px"] is not None])) if rows else None,
                "seconds_per_frame": t.per_frame_s, "boxes_s_per_frame": t.boxes_s / max(t.frames, 1),
                "detector_boxes": t.detector_boxes, "blazepose_boxes": t.blazepose_boxes, "peel_runs": t.peel_runs,
                "peel_crops": t.peel_crops, "rows": rows,
            }
            kd.timing = DetectionTiming()
            counts = []
            for path in panoptic:
                rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
                counts.append(len(kd.detect(rgb, path.name).people))
            t = kd.timing
            result["panoptic"][name] = {
                "images": len(counts), "detections": int(sum(counts)), "per_image": counts,
                "seconds_per_frame": t.per_frame_s, "detector_boxes": t.detector_boxes, "blazepose_boxes": t.blazepose_boxes,
                "peel_runs": t.peel_runs, "peel_crops": t.peel_crops,
            }
            kd.timing = DetectionTiming()
            counts = []
            for rgb in six_people_frames() if panoptic else []:
                counts.append(len(kd.detect(rgb, "six").people))
            result["six_people"][name] = {"images": len(counts), "detections": int(sum(counts)),
                                          "seconds_per_frame": kd.timing.per_frame_s}
        print(json.dumps({k: {kk: vv for kk, vv in v[name].items() if kk not in ("rows", "per_image")} for k, v in result.items()}), flush=True)
    return result


def print_table(result: dict) -> None:
    print(f"\n{'pose2sim_lab (1 person)':<28}{'found':>10}{'median px':>11}{'s/frame':>9}{'boxes: det + BP':>17}")
    for name, r in result["pose2sim"].items():
        print(f"{name:<28}{r['found']:>6}/{r['frames']:<3}{r['median_px'] or float('nan'):>11.1f}{r['seconds_per_frame']:>9.3f}"
              f"{r['detector_boxes']:>10} + {r['blazepose_boxes']}")
    print(f"\n{'panoptic_5view (<=3/image)':<28}{'detections':>11}{'s/frame':>9}{'boxes: det + BP':>17}")
    for name, r in result["panoptic"].items():
        print(f"{name:<28}{r['detections']:>7}/{3 * r['images']:<3}{r['seconds_per_frame']:>9.3f}{r['detector_boxes']:>10} + {r['blazepose_boxes']}")
    print(f"\n{'six people (2 views stacked)':<28}{'detections':>11}{'s/frame':>9}   (machine shared: compare rows, not runs)")
    for name, r in result["six_people"].items():
        print(f"{name:<28}{r['detections']:>7}/{6 * r['images']:<3}{r['seconds_per_frame']:>9.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=5, help="instants per pose2sim camera")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--sources", default=None, help="comma-separated box sources to run (default: all)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    result = run(args)
    result["args"] = vars(args)
    print_table(result)
    write_result(result, args.out, "humans_keypoints")


if __name__ == "__main__":
    main()
