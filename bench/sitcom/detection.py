"""The humans stage's own 2D front end (person boxes + BlazePose, `keypoints.source = "detect"`) on a generated
sitcom episode, scored against its truth: people detected, false detections, 2D PCK@0.5, and (with --reid, on a
finished demo) re-ID at the shot changes from a rerun of the humans stage.

    python -m bench.sitcom.detection DIR [--rows defaults,...] [--keypoints JSON] [--reid --work DIR] [--out FILE]

DIR is a `sitcoms3d demo` output or a `sitcoms3d generate` output (episode/, truth/). The keypoint pass runs on the
episode's frames in truth order (a new left/right track at each shot, as the stage does) with each row's
`humans.keypoints` options (ROWS, plus --keypoints overrides on every row); scoring is
evaluation/episode/score.py `score_detections` (a true person with >= 4 visible joints is expected; a detection
matched to nobody is false). With --reid (a demo's DIR only) the whole humans stage runs again per row on a
hard-linked copy of DIR/result under --work, with the demo's own options and the row's keypoint options, and its
re-ID is scored (`score_reid`) along with the detections that run kept.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from bench.humans.panoptic_detection import FRONT_END_ROWS
from evaluation.episode.score import score_detections, score_reid
from services.humans.keypoints.config import KeypointsConfig
from services.humans.keypoints.gaps import fill_track_gaps, refind
from services.humans.keypoints.sources import DetectionTiming, KeypointDetector
from shared.contracts import artifacts as keys
from shared.contracts.boxes import Box
from shared.contracts.humans import ReidFile
from shared.contracts.keypoints import KeypointFrame, KeypointsFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.stage_contract import deep_merge
from shared.store.local import LocalStore

# Rows: the product's defaults first (the headline); the others take parts of the front end away.
ROWS: dict[str, dict] = {
    "defaults": {},
    "no whole-frame or peel passes": {"blazepose_boxes": False, "peel_passes": 0},
    "no track gaps": {"track_gaps": {"enabled": False}},
    **FRONT_END_ROWS,
}


def detect_episode(episode: Path, truth: SyntheticTruth, conf: KeypointsConfig) -> tuple[KeypointsFile, DetectionTiming]:
    """The stage's keypoint pass on the episode's frames: per frame, then the people confirmed from nearby frames of
    their shot (`conf.track_gaps`)."""
    found: dict[str, KeypointFrame] = {}
    boxes: dict[str, list[Box]] = {}
    shots: dict[str, list[str]] = {}
    timing = DetectionTiming()

    def read(name: str):
        bgr = cv2.imread(str(episode / name))
        if bgr is None:
            raise SystemExit(f"frame {name} not found under {episode}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    with KeypointDetector(conf, timing) as kd:
        for frame in truth.frames:
            if frame.shot not in shots:
                kd.new_sequence()
            shots.setdefault(frame.shot, []).append(frame.image_name)
            found[frame.image_name], boxes[frame.image_name] = kd.detect_boxed(read(frame.image_name), frame.image_name)
        found, _ = fill_track_gaps(list(shots.values()), found, boxes,
                                   lambda rgb, f, source, own: refind(kd, rgb, f, source, own, conf.track_gaps),
                                   read, conf.track_gaps)
    return KeypointsFile(source="detect", frames=[found[f.image_name] for f in truth.frames]), timing


def rerun_reid(demo: Path, work: Path, name: str, keypoints: dict, truth: SyntheticTruth) -> dict:
    """The humans stage again on a linked copy of the demo's store, detecting its own 2D with `keypoints`."""
    from services.pipeline.embedded import run_embedded
    from shared.store.local import linked_copy

    base = json.loads((demo / "demo_report.json").read_text())["options"]
    options = deep_merge(base, {"humans": deep_merge(base.get("humans", {}), {"keypoints": keypoints})})
    result = work / name.replace(" ", "_").replace("/", "-") / "result"
    linked_copy(demo / "result", result)
    for key in (keys.HUMANS, keys.HUMANS_KEYPOINTS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.HUMANS_REPORT):
        (result / key).unlink(missing_ok=True)  # a fresh run
    t0 = time.perf_counter()
    run_embedded(demo / "episode", result, ["humans"], options=options, progress=False)
    store = LocalStore(result)
    kp = store.get_model(keys.HUMANS_KEYPOINTS, KeypointsFile)
    return {"seconds": time.perf_counter() - t0, "detections": score_detections(kp, truth).model_dump(),
            "reid": score_reid(store.get_model(keys.HUMANS_REID, ReidFile), kp, truth).model_dump()}


def run(args: argparse.Namespace) -> dict:
    cv2.setNumThreads(args.threads)
    truth = SyntheticTruth.model_validate_json((args.dir / "truth" / "truth.json").read_text())
    extra = json.loads(args.keypoints)
    out: dict = {"dir": str(args.dir), "load_before": os.getloadavg(), "rows": {}}
    for name in args.rows.split(","):
        settings = deep_merge(ROWS[name], extra)
        conf = KeypointsConfig.model_validate(deep_merge(settings, {"detector": {"num_threads": args.threads},
                                                                     "yolo": {"num_threads": args.threads}}))
        kp, timing = detect_episode(args.dir / "episode", truth, conf)
        row = {"settings": settings, "detections": score_detections(kp, truth).model_dump(),
               "seconds_per_frame": timing.per_frame_s, "timing": timing.model_dump()}
        if args.reid:
            row["rerun"] = rerun_reid(args.dir, args.work, name, settings, truth)
        out["rows"][name] = row
        print(json.dumps({name: {k: v for k, v in row.items() if k != "settings"}}), flush=True)
    out["load_after"] = os.getloadavg()
    return out


def print_table(result: dict) -> None:
    print(f"\n{Path(result['dir']).name:<34}{'detected':>12}{'false':>7}{'PCK@0.5':>9}{'s/frame':>9}{'re-ID F1':>10}")
    for name, r in result["rows"].items():
        d = r["detections"]
        pck = "" if d["pck_at_0_5"] is None else f"{100 * d['pck_at_0_5']:.1f}%"
        f1 = r.get("rerun", {}).get("reid", {}).get("f1")
        print(f"{name:<34}{d['detected']:>7}/{d['true_people']:<4}{d['false_detections']:>7}{pck:>9}"
              f"{r['seconds_per_frame']:>9.3f}{'' if f1 is None else f'{f1:.3f}':>10}")
    print(f"(load average before {result['load_before'][0]:.1f}, after {result['load_after'][0]:.1f}: "
          "compare s/frame between rows of one run only)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path, help="a demo or generate output folder (episode/, truth/)")
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of: {', '.join(ROWS)}")
    ap.add_argument("--keypoints", default="{}", help="JSON overrides of humans.keypoints on every row")
    ap.add_argument("--reid", action="store_true", help="rerun the humans stage per row (a demo's folder) for re-ID")
    ap.add_argument("--work", type=Path, default=None, help="where the reruns' linked copies go (with --reid)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if args.reid and args.work is None:
        raise SystemExit("--reid needs --work")
    result = run(args)
    result["args"] = {k: str(v) for k, v in vars(args).items()}
    print_table(result)
    write_result(result, args.out, "sitcom_detection")


if __name__ == "__main__":
    main()
