"""Where the product's 2D detector (BlazePose) puts a person's hips and shoulders, against independent labels.

The fits reproject the body model's joints (anny's COCO keypoint regressor) onto the detector's keypoints; a
detector whose "hip" sits elsewhere on the body pulls every fitted torso short or long. This bench measures, per
data set and person-view, the detector's offset from a reference labelling of the same person, in the body's own
frame as the image shows it:

* ``hip_along``: (detected hip centre - reference hip centre) along the reference torso axis (hip centre ->
  shoulder centre), over the reference torso length; positive = towards the shoulders;
* ``shoulder_along``: the same for the shoulder centre;
* ``hip_width``: detected hip width / reference hip width (views whose reference hip width is at least
  `min_width_share` of the torso length: side views say nothing about the width).

References (each independent of BlazePose):
* ``coco``: 4 COCO val2017 images, human-labelled COCO keypoints (h36m_coco_shelf/tests/data/coco);
* ``pose2sim``: the OpenPose BODY_25B detections of pose2sim_lab (COCO-trained hips), all 4 cameras, the
  product's front end on the videos (cached with --detections, as bench/humans/pose2sim.py);
* ``h36m``: the 4 Human3.6M frames' 2D joints (projected mocap hip-joint centres: a different definition, lower and
  wider than COCO's skin-level hips, listed for comparison);
* ``generated``: a finished demo's own detections (result/humans/keypoints.json) against its truth's projected
  joints (anny's COCO regressor itself: what the fits reproject), with --demo.

    python bench/humans/hip_landmarks.py --detections /tmp/p2s_det.json --demo out/demo_default
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import SHARED_DATA, write_result  # noqa: E402
from services.humans import skeleton  # noqa: E402
from shared.contracts.keypoints import PersonKeypoints  # noqa: E402

J = skeleton.JOINT_INDEX
HIP_L, HIP_R, SH_L, SH_R = J["left_hip"], J["right_hip"], J["left_shoulder"], J["right_shoulder"]
TORSO = [HIP_L, HIP_R, SH_L, SH_R]
COCO = SHARED_DATA / "h36m_coco_shelf/tests/data/coco"


def offsets(det_xy: np.ndarray, det_conf: np.ndarray, ref_xy: np.ndarray, ref_seen: np.ndarray,
            min_conf: float, min_width_share: float) -> dict | None:
    """One person-view's offsets (module docstring), None unless both see the four torso joints."""
    if not (ref_seen[TORSO].all() and (det_conf[TORSO] >= min_conf).all()):
        return None
    hip_r, sh_r = ref_xy[[HIP_L, HIP_R]].mean(0), ref_xy[[SH_L, SH_R]].mean(0)
    axis = sh_r - hip_r
    length = float(np.linalg.norm(axis))
    if length < 10.0:  # pixels: too small to measure
        return None
    u = axis / length
    hip_d, sh_d = det_xy[[HIP_L, HIP_R]].mean(0), det_xy[[SH_L, SH_R]].mean(0)
    width_r = float(np.linalg.norm(ref_xy[HIP_L] - ref_xy[HIP_R]))
    out = {"hip_along": float((hip_d - hip_r) @ u / length), "shoulder_along": float((sh_d - sh_r) @ u / length),
           "torso_px": length, "hip_width": None}
    if width_r >= min_width_share * length:
        out["hip_width"] = float(np.linalg.norm(det_xy[HIP_L] - det_xy[HIP_R]) / width_r)
    return out


def nearest(people: list[PersonKeypoints], ref_xy: np.ndarray, ref_seen: np.ndarray) -> PersonKeypoints | None:
    best, best_err = None, np.inf
    for p in people:
        both = (p.conf() > 0) & ref_seen
        if both.sum() < 4:
            continue
        err = float(np.median(np.linalg.norm(p.xy()[both] - ref_xy[both], axis=-1)))
        if err < best_err:
            best, best_err = p, err
    return best


def _detector():
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.sources import KeypointDetector

    return KeypointDetector(KeypointsConfig())


def coco_rows(args) -> list[dict]:
    from services.humans.keypoints.io import parse_coco

    rows = []
    frames = parse_coco(COCO / "test_coco.json")
    with _detector() as kd:
        for frame in frames:
            if not frame.people:
                continue
            rgb = cv2.cvtColor(cv2.imread(str(COCO / frame.image)), cv2.COLOR_BGR2RGB)
            found = kd.detect(rgb, frame.image).people
            for ref in frame.people:
                det = nearest(found, ref.xy(), ref.conf() > 0)
                if det is not None and (o := offsets(det.xy(), det.conf(), ref.xy(), ref.conf() > 0, args.min_conf,
                                                     args.min_width_share)):
                    rows.append({"set": "coco", "view": frame.image, **o})
    return rows


def pose2sim_rows(args) -> list[dict]:
    from bench.humans import pose2sim as p2s
    from services.humans.keypoints.io import parse_openpose

    root = p2s.DEFAULT_ROOT
    cams = p2s.load_cameras(root / "S00_Calibration" / "Calib_qualisys.toml")
    truth, mask = p2s.load_trc(root / p2s.TRIAL / "pose-3d" / "S00_P00_T01_BalancingTrial_0-100.trc")
    n_frames = truth.shape[0]
    det_args = argparse.Namespace(detections=args.detections, threads=1)
    own, _ = p2s.detect_videos(root / p2s.TRIAL / "videos", cams, n_frames, det_args)
    rows = []
    for c in cams:
        for f in range(n_frames):
            ops = parse_openpose(root / p2s.TRIAL / "pose" / f"cam{c:02d}_json" / f"cam{c:02d}.{f:04d}.json").people
            r = p2s.main_person(ops, cams[c][0], truth[f], mask)
            if r is None:
                continue
            ref = ops[r]
            det = nearest(own[(c, f)].people, ref.xy(), ref.conf() >= args.min_conf)
            if det is not None and (o := offsets(det.xy(), det.conf(), ref.xy(), ref.conf() >= args.min_conf,
                                                 args.min_conf, args.min_width_share)):
                rows.append({"set": "pose2sim", "view": f"cam{c}/{f}", **o})
    return rows


def h36m_rows(args) -> list[dict]:
    from bench.humans import h36m

    data = np.load(h36m.H36M / "test_h36m_body3d.npz")
    rows = []
    with _detector() as kd:
        for n, imgname in enumerate(data["imgname"]):
            ref = h36m.gt_person(data["part"][n])
            rgb = cv2.cvtColor(cv2.imread(str(h36m.H36M / str(imgname))), cv2.COLOR_BGR2RGB)
            det = nearest(kd.detect(rgb, str(imgname)).people, ref.xy(), ref.conf() > 0)
            if det is not None and (o := offsets(det.xy(), det.conf(), ref.xy(), ref.conf() > 0, args.min_conf,
                                                 args.min_width_share)):
                rows.append({"set": "h36m", "view": str(imgname), **o})
    return rows


def generated_rows(args) -> list[dict]:
    from evaluation.episode.score import truth_matches
    from shared.contracts.keypoints import KeypointsFile
    from shared.synthetic.sitcom import load_truth

    demo = Path(args.demo)
    truth = load_truth(demo / "truth" / "truth.json")
    kp = KeypointsFile.model_validate_json((demo / "result" / "humans" / "keypoints.json").read_text())
    rows = []
    for frame in kp.frames:
        for d, ref in truth_matches(truth, frame.image, [np.c_[p.xy(), p.conf()] for p in frame.people]).items():
            det = frame.people[d]
            o = offsets(det.xy(), det.conf(), np.asarray(ref.joints_px), np.asarray(ref.joint_visible), args.min_conf,
                        args.min_width_share)
            if o:
                rows.append({"set": "generated", "view": f"{frame.image}/{ref.actor_id}", **o})
    return rows


def summarise(rows: list[dict]) -> dict:
    out = {}
    for name in dict.fromkeys(r["set"] for r in rows):
        sel = [r for r in rows if r["set"] == name]
        s = {"views": len(sel)}
        for key in ("hip_along", "shoulder_along", "hip_width"):
            v = np.array([r[key] for r in sel if r[key] is not None])
            s[key] = None if not len(v) else {"median": float(np.median(v)), "q25": float(np.percentile(v, 25)),
                                              "q75": float(np.percentile(v, 75)), "n": int(len(v))}
        out[name] = s
    return out


def print_table(summary: dict) -> None:
    print(f"\n{'reference':<12}{'views':>6}{'hip along torso':>24}{'shoulder along torso':>26}{'hip width ratio':>24}")
    print(f"{'':<12}{'':>6}{'median [q25, q75]':>24}{'median [q25, q75]':>26}{'median [q25, q75] (n)':>24}")

    def cell(s):
        return "-" if s is None else f"{s['median']:+.3f} [{s['q25']:+.3f}, {s['q75']:+.3f}]"

    for name, s in summary.items():
        w = s["hip_width"]
        wtxt = "-" if w is None else f"{w['median']:.3f} [{w['q25']:.2f}, {w['q75']:.2f}] ({w['n']})"
        print(f"{name:<12}{s['views']:>6}{cell(s['hip_along']):>24}{cell(s['shoulder_along']):>26}{wtxt:>24}")
    print("(fractions of the reference torso length, hip centre -> shoulder centre; positive: towards the shoulders)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sets", default="coco,pose2sim,h36m,generated")
    ap.add_argument("--detections", default=None, help="JSON cache of the front end's pose2sim keypoints")
    ap.add_argument("--demo", default=None, help="a finished `sitcoms3d demo` folder (the generated set)")
    ap.add_argument("--min-conf", type=float, default=0.3, help="torso joints below this confidence are not used")
    ap.add_argument("--min-width-share", type=float, default=0.2)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    makers = {"coco": coco_rows, "pose2sim": pose2sim_rows, "h36m": h36m_rows, "generated": generated_rows}
    rows = []
    for name in args.sets.split(","):
        if name == "generated" and not args.demo:
            print("generated: no --demo given, skipped")
            continue
        rows += makers[name](args)
        print(f"{name}: {sum(r['set'] == name for r in rows)} person-views", flush=True)
    summary = summarise(rows)
    print_table(summary)
    write_result({"rows": rows, "summary": summary, "args": vars(args)}, args.out, "humans_hip_landmarks")


if __name__ == "__main__":
    main()
