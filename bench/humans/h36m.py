"""Benchmark monocular fitting with the known camera on the 4 Human3.6M frames of h36m_coco_shelf.

Each frame (S1, S5, S7, S8; one camera each) is fitted on its own by the stage's monocular fit with
the frame's calibrated camera (cameras.pkl: f, c, and the pose: a camera point x maps to the world
point R x + T, metres; the fit runs in the H36M world frame), shape free (a single frame has no shot
change to give the person's shape), no structure term.
Ground truth: the camera-frame 3D joints `S` of test_h36m_body3d.npz (metres, 17-joint H36M order); the
fitted world joints are taken into the camera frame to compare.

Support surfaces (`--support`, rows "floor" and "none"): the H36M world has its floor at z = 0. The
bench gives the fit the floor as a user's scene would give it, a point set: a 0.25 m grid of points on
z = 0 over 12 x 12 m around the camera, made into support surfaces by `support.from_points` (the path
the stage takes with SfM points where there is no NeRF), gravity from the camera's up refined by the
points' plane. This is a convenient input (not derived from the images); nothing of the subject's
position is read.

Joints compared (12, the H36M joints the 23-joint skeleton shares): shoulders, elbows, wrists, hips,
knees, ankles (H36M "Foot" is the ankle). H36M hips are hip-joint centres from mocap, the skeleton's
hips are anny's COCO-regressed hips: part of any error is that definition gap, which root-relative
and PA alignment do not remove.

2D inputs, two rows per frame:
* `gt2d`: the dataset's 2D joints `part` (the projection of `S`), on the 12 joints;
* `detected`: the stage's own detector (person boxes + BlazePose) on the image, the detection nearest
  the ground-truth 2D, undistorted with the camera's k1 k2 k3 p1 p2.
Metrics (mm): MPJPE in the camera frame (absolute: depth from one view counts), root-relative MPJPE
(pelvis = mid-hips of each skeleton subtracted), PA-MPJPE, and the pelvis depth error. With the shape
free, the absolute error is dominated by depth: one view gives a body's distance only through its
assumed size (height prior 1.72 +- 0.11 m), which is what the stage's shot-change shape removes.

    python bench/humans/h36m.py --out bench/results/humans_h36m.json
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from evaluation.humans import metrics  # noqa: E402
from services.humans import skeleton  # noqa: E402
from services.humans.body.anny import AnnyBody, AnnyConfig  # noqa: E402
from services.humans.cameras import Camera, undistort_points  # noqa: E402
from services.humans.keypoints.config import KeypointsConfig  # noqa: E402
from services.humans.keypoints.sources import KeypointDetector  # noqa: E402
from services.humans.keypoints.config import ParseConfig  # noqa: E402
from shared.contracts.keypoints import PersonKeypoints  # noqa: E402
from services.humans.keypoints.io import make_person  # noqa: E402
from services.humans.fit.config import MonocularConfig  # noqa: E402
from services.humans.fit.monocular import fit_monocular  # noqa: E402
from services.humans.fit import support as supports  # noqa: E402
from bench.common import write_result

H36M = Path(__file__).resolve().parents[3] / "shared/data/h36m_coco_shelf/tests/data/h36m"
# H36M 17: 0 pelvis 1 RHip 2 RKnee 3 RFoot 4 LHip 5 LKnee 6 LFoot 7 spine 8 thorax 9 neck/nose 10 head
# 11 LShoulder 12 LElbow 13 LWrist 14 RShoulder 15 RElbow 16 RWrist.
FROM_H36M = {
    "left_shoulder": 11, "right_shoulder": 14, "left_elbow": 12, "right_elbow": 15, "left_wrist": 13, "right_wrist": 16,
    "left_hip": 4, "right_hip": 1, "left_knee": 5, "right_knee": 2, "left_ankle": 6, "right_ankle": 3,
}
OURS = [skeleton.JOINT_INDEX[n] for n in FROM_H36M]
THEIRS = list(FROM_H36M.values())


def camera_of(cams: dict, imgname: str) -> tuple[Camera, np.ndarray]:
    subject = imgname.split("/")[0]
    cam_id = imgname.split(".")[1].split("/")[0]
    c = cams[(subject, cam_id)]
    f, cc = np.asarray(c["f"], float).ravel(), np.asarray(c["c"], float).ravel()
    K = np.array([[f[0], 0, cc[0]], [0, f[1], cc[1]], [0, 0, 1.0]])
    k, p = np.asarray(c["k"], float).ravel(), np.asarray(c["p"], float).ravel()
    dist = np.array([k[0], k[1], p[0], p[1], k[2]])
    R_c2w, centre = np.asarray(c["R"], float), np.asarray(c["T"], float).reshape(3)
    return Camera(K, R_c2w.T, -R_c2w.T @ centre, int(c["w"]), int(c["h"]), cam_id), dist


def floor_points(cam: Camera, half_m: float = 6.0, step_m: float = 0.25) -> np.ndarray:
    """A grid of points on the H36M floor (z = 0) around the camera: the user-supplied floor."""
    g = np.arange(-half_m, half_m + 1e-9, step_m)
    x, y = np.meshgrid(g + cam.center[0], g + cam.center[1])
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], 1)


def gt_person(part: np.ndarray) -> PersonKeypoints:
    xy = np.zeros((skeleton.NUM_JOINTS, 2))
    conf = np.zeros(skeleton.NUM_JOINTS)
    xy[OURS], conf[OURS] = part[THEIRS, :2], 1.0
    item = make_person(xy, conf, tuple(range(skeleton.NUM_JOINTS)), source="h36m", image=None, index=0, config=ParseConfig())
    assert isinstance(item, PersonKeypoints)
    return item


def nearest(people: list[PersonKeypoints], ref: PersonKeypoints) -> PersonKeypoints | None:
    best, best_err = None, np.inf
    for p in people:
        both = (p.conf() > 0) & (ref.conf() > 0)
        if both.sum() < 4:
            continue
        err = float(np.median(np.linalg.norm(p.xy()[both] - ref.xy()[both], axis=-1)))
        if err < best_err:
            best, best_err = p, err
    return best


def errors(pred: np.ndarray, gt17: np.ndarray) -> dict:
    p, g = pred[OURS], gt17[THEIRS]
    hips_p = pred[[skeleton.JOINT_INDEX["left_hip"], skeleton.JOINT_INDEX["right_hip"]]].mean(0)
    hips_g = gt17[[1, 4]].mean(0)
    return {
        "mpjpe_mm": 1000 * float(metrics.mpjpe(p, g)),
        "root_mpjpe_mm": 1000 * float(metrics.mpjpe(p - hips_p, g - hips_g)),
        "pa_mpjpe_mm": 1000 * float(metrics.pa_mpjpe(p, g)),
        "depth_error_mm": 1000 * float(hips_p[2] - hips_g[2]),
    }


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    data = np.load(H36M / "test_h36m_body3d.npz")
    with open(H36M / "cameras.pkl", "rb") as fh:
        cams = pickle.load(fh)
    model = AnnyBody(AnnyConfig(cache_dir=Path(args.anny_cache) if args.anny_cache else None))
    mcfg = MonocularConfig(use_shape=False, use_structure=False, use_support=True)  # metric world: the floor holds
    rows = []
    with KeypointDetector(KeypointsConfig()) as kd:
        for n, imgname in enumerate(data["imgname"]):
            cam, dist = camera_of(cams, str(imgname))
            gt3d = data["S"][n, :, :3]
            ref = gt_person(data["part"][n])
            rgb = cv2.cvtColor(cv2.imread(str(H36M / str(imgname))), cv2.COLOR_BGR2RGB)
            t0 = time.perf_counter()
            found = kd.detect(rgb, str(imgname))
            det_s = time.perf_counter() - t0
            det = nearest(found.people, ref)
            inputs = {"gt2d": ref}
            if det is not None:
                xy, seen = det.xy(), det.conf() > 0
                xy[seen] = undistort_points(xy[seen], cam.K, dist)
                inputs["detected"] = det.model_copy(update={"joints": xy.tolist()})
            floor = supports.from_points(floor_points(cam), supports.cameras_up([cam]), cameras=[cam])
            for support in args.support.split(","):
                for name, person in inputs.items():
                    fit = fit_monocular(model, [cam], [person], None, mcfg, support=floor if support == "floor" else None)
                    row = {"frame": str(imgname).split("/")[1], "input": name, "support": support,
                           **errors(cam.to_camera(fit.joints[0]), gt3d), "height_m": float(fit.height_m[0]),
                           "reproj_px": float(fit.reproj_px[0]), "seconds": fit.seconds,
                           "flipped": bool(fit.flipped[0]) if fit.flipped is not None else False,
                           "support_gap_m": float(fit.support_gap_m[0]) if fit.support_gap_m is not None else None}
                    if name == "detected":
                        row["detection_s"] = det_s
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    summary = {}
    for support in args.support.split(","):
        for name in ("detected", "gt2d"):
            sel = [r for r in rows if r["input"] == name and r["support"] == support]
            if sel:
                keys = ("mpjpe_mm", "root_mpjpe_mm", "pa_mpjpe_mm")
                summary[f"{name}/{support}"] = {**{k: float(np.mean([r[k] for r in sel])) for k in keys},
                                                "abs_depth_error_mm": float(np.mean([abs(r["depth_error_mm"]) for r in sel])),
                                                "frames": len(sel)}
    return {"rows": rows, "summary": summary}


def print_table(result: dict) -> None:
    print(f"\n{'frame':<34}{'2D input':<10}{'support':<8}{'MPJPE':>8}{'root-rel':>10}{'PA-MPJPE':>10}{'depth err':>11}"
          f"{'height':>8}{'feet gap':>9}{'flip':>5}")
    for r in sorted(result["rows"], key=lambda r: (r["support"] != "floor", r["input"] != "detected")):
        gap = "" if r["support_gap_m"] is None else f"{r['support_gap_m']:.3f}"
        print(f"{r['frame']:<34}{r['input']:<10}{r['support']:<8}{r['mpjpe_mm']:>8.1f}{r['root_mpjpe_mm']:>10.1f}"
              f"{r['pa_mpjpe_mm']:>10.1f}{r['depth_error_mm']:>11.1f}{r['height_m']:>8.2f}{gap:>9}{'y' if r['flipped'] else '':>5}")
    for name, s in result["summary"].items():
        print(f"{'mean (' + str(s['frames']) + ' frames)':<34}{name:<18}{s['mpjpe_mm']:>8.1f}{s['root_mpjpe_mm']:>10.1f}"
              f"{s['pa_mpjpe_mm']:>10.1f}{s['abs_depth_error_mm']:>11.1f} (|depth|)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--anny-cache", default=None)
    ap.add_argument("--support", default="floor,none", help="rows: floor (the floor point set), none (no support)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if not H36M.is_dir():
        sys.exit(f"h36m data not found at {H36M}")
    result = run(args)
    result["args"] = vars(args)
    print_table(result)
    write_result(result, args.out, "humans_h36m")


if __name__ == "__main__":
    main()
