"""Speed of the analytics stage (gaze + cinematography) on a 1,000-frame humans.json, one torch thread, beside the
time the face check adds to the humans stage's keypoint pass for the same frames.

The 1,000 frames are a real result's frames repeated under new names (default: the quick demo's store,
out/demo/result): each repetition renames its frames and shots, so the episode has as many cuts per
frame as the source. Its cameras.json, density grid and SfM points come along. Times the stage's `main` as the
worker runs it (the body model built inside), then again with a body model already built, and its parts.
The face check (services/persons/face.py) runs in the humans stage on the frames its keypoint pass has decoded: it
is timed here on the result's own detections (humans/keypoints.json) and frames over the same 1,000 frames, with
the decoding (which the keypoint pass does anyway) timed apart.

    python -m bench.apps.analytics_speed --result out/demo/result --frames 1000
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from bench.common import write_result
from services.analytics import stage as analytics_stage
from services.humans.body.anny import AnnyBody
from services.humans.keypoints.sources import decode_rgb
from services.persons.face import FaceCheck, FaceCheckConfig
from services.pipeline.registry import stage_spec
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.contracts.keypoints import KeypointsFile
from shared.contracts.jobs import Stage
from shared.stage_context import SilentContext
from shared.stage_contract import StageRun
from shared.store.local import LocalStore


def repeated(result: Path, frames: int, out: Path) -> tuple[int, int]:
    """Write a store under `out` with `frames` frames made from `result`'s; (source frames, people)."""
    humans = HumansFile.model_validate_json((result / keys.HUMANS).read_text())
    cameras = CamerasFile.model_validate_json((result / keys.CAMERAS).read_text()).by_name()
    src = humans.frames
    period = max((f.time_s or 0.0) for f in src) + 1.0
    new_frames, new_cams = [], []
    for k in range(frames):
        rep, f = divmod(k, len(src))
        f = src[f]
        name, shot = f"r{rep:03d}/{f.image_name}", f"r{rep:03d}_{f.shot}"
        time_s = None if f.time_s is None else f.time_s + rep * period
        new_frames.append(f.model_copy(update={"image_name": name, "shot": shot, "time_s": time_s}))
        new_cams.append(cameras[f.image_name].model_copy(update={"image_name": name, "shot": shot, "time_s": time_s}))
    store = LocalStore(out)
    store.put_json(keys.HUMANS, humans.model_copy(update={"frames": new_frames}))
    store.put_bytes(keys.CAMERAS, CamerasFile(frames=new_cams).to_json().encode())
    for key in (keys.NERF_DENSITY_GRID, keys.SPARSE_POINTS):
        if (result / key).exists():
            store.put_file(key, result / key)
    return len(src), sum(len(f.people) for f in new_frames)


def face_check_seconds(result: Path, frames: int) -> dict[str, float | int]:
    """The humans stage's face check over `frames` frames (the result's repeated, in humans.json's order) on the
    result's detections: the seconds of the check, of decoding the frames (the keypoint pass's anyway), and the
    detections scored."""
    order = [f.image_name for f in HumansFile.model_validate_json((result / keys.HUMANS).read_text()).frames]
    detections = {f.image: f for f in
                  KeypointsFile.model_validate_json((result / keys.HUMANS_KEYPOINTS).read_text()).frames}
    decode, scored = 0.0, 0
    with FaceCheck(FaceCheckConfig(), print) as check:
        for k in range(frames):
            name = order[k % len(order)]
            frame, image = detections.get(name), result / (keys.FRAMES_PREFIX + name)
            if frame is None or not frame.people or not image.exists():
                continue
            t0 = time.perf_counter()
            rgb = decode_rgb(image.read_bytes(), name)
            decode += time.perf_counter() - t0
            scored += sum(p.face_score is not None for p in check.check(rgb, frame).people)
        return {"face_check_s": check.seconds, "decode_s": decode, "scored": scored}


def run_once(store_dir: Path, body: AnnyBody | None, plots: bool) -> tuple[float, dict]:
    with tempfile.TemporaryDirectory() as work:
        run = StageRun(store=LocalStore(store_dir), ctx=SilentContext(), work_dir=Path(work))
        t0 = time.perf_counter()
        summary = analytics_stage.main(stage_spec(Stage.ANALYTICS).make_config({"plots": plots}), run, body=body)
        return time.perf_counter() - t0, summary.model_dump()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--result", default="out/demo/result",
                    help="a finished store with humans.json (default: the README's `sitcoms3d demo --out out/demo`)")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--out", default=None, help="JSON path (default bench/results/analytics_speed.json)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        store_dir = Path(tmp) / "store"
        source_frames, people = repeated(Path(args.result), args.frames, store_dir)
        cold, summary = run_once(store_dir, None, plots=True)
        t0 = time.perf_counter()
        body = AnnyBody()
        build = time.perf_counter() - t0
        warm, summary_warm = run_once(store_dir, body, plots=True)
    faces = face_check_seconds(Path(args.result), args.frames)
    rows = [("frames (source frames repeated)", f"{args.frames} ({source_frames})"),
            ("fitted people", str(people)),
            ("stage, body model built inside (as a worker runs it)", f"{cold:.2f} s"),
            ("body model build alone", f"{build:.2f} s"),
            ("stage with a built body model", f"{warm:.2f} s")]
    rows += [(f"  part: {k}", f"{v:.2f} s") for k, v in summary_warm["timings_s"].items()]
    rows += [(f"humans stage: face check added ({faces['scored']} heads scored)", f"{faces['face_check_s']:.2f} s"),
             ("humans stage: decoding those frames (its keypoint pass does anyway)", f"{faces['decode_s']:.2f} s")]
    for name, value in rows:
        print(f"  {name:<56} {value}")
    write_result({"frames": args.frames, "source": args.result, "source_frames": source_frames, "people": people,
                  "seconds_cold": cold, "seconds_body_build": build, "seconds_warm": warm,
                  "timings_cold": summary["timings_s"], "timings_warm": summary_warm["timings_s"],
                  "humans_face_check": faces, "goal_s": 10.0, "torch_threads": 1}, args.out, "analytics_speed")


if __name__ == "__main__":
    main()
