"""Benchmark the human fitting on pose2sim_lab: two calibrated cameras at one instant as a shot change.

For each instant and camera pair, every candidate pair of detections is fitted (multishot, one batch),
the Hungarian match is checked, and the main person's fitted joints are compared with the
Pose2Sim-triangulated .trc markers (world = (trcZ, trcX, trcY)), and projected into the two held-out
cameras for cross-view PCK@0.5 (torso diameter) against their OpenPose detections. Then monocular
fits (shape fixed to the track's shape from the first shot change) are timed and scored per camera.

The .trc markers are themselves triangulated OpenPose BODY_25B detections, not marker truth.
Markers used (19): nose, shoulders, elbows, wrists, hips, knees, ankles, big toes, small toes, heels.
The .trc Neck and Head (top) have no joint in the 23-joint skeleton and are left out.

    python bench/humans/pose2sim.py --frames 20 --pairs 1-2,3-4,1-3,2-4 --out /tmp/pose2sim.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from services.humans import metrics, multishot, reid, skeleton  # noqa: E402
from services.humans.body_model import AnnyBody, AnnyConfig  # noqa: E402
from services.humans.cameras import Camera, undistort_points  # noqa: E402
from services.humans.keypoints_io import KeypointFrame, PersonKeypoints, parse_openpose  # noqa: E402
from services.humans.monocular import MonocularConfig, fit_monocular  # noqa: E402

DEFAULT_ROOT = Path("/work/shared/data/pose2sim_lab/Pose2Sim/S00_Demo_Session")
TRIAL = "S00_P00_SingleParticipant/S00_P00_T01_BalancingTrial"
TRC_TO_SKELETON = {
    "Nose": "nose", "RShoulder": "right_shoulder", "LShoulder": "left_shoulder", "RElbow": "right_elbow",
    "LElbow": "left_elbow", "RWrist": "right_wrist", "LWrist": "left_wrist", "RHip": "right_hip", "LHip": "left_hip",
    "RKnee": "right_knee", "LKnee": "left_knee", "RAnkle": "right_ankle", "LAnkle": "left_ankle",
    "RBigToe": "right_big_toe", "LBigToe": "left_big_toe", "RSmallToe": "right_small_toe",
    "LSmallToe": "left_small_toe", "RHeel": "right_heel", "LHeel": "left_heel",
}


def load_cameras(path: Path) -> dict[int, tuple[Camera, np.ndarray]]:
    import cv2

    cal = tomllib.loads(path.read_text())
    out = {}
    for key, c in cal.items():
        if not key.startswith("cam_"):
            continue
        R, _ = cv2.Rodrigues(np.array(c["rotation"], float))
        cam = Camera(np.array(c["matrix"], float), R, np.array(c["translation"], float), int(c["size"][0]), int(c["size"][1]), key)
        out[int(key.split("_")[1])] = (cam, np.array(c["distortions"], float))
    return out


def load_trc(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """World joints [F,23,3] (NaN where the .trc has no such marker) and the mask [23] of mapped joints."""
    lines = path.read_text().splitlines()
    names = [x for x in lines[3].split("\t")[2:] if x]
    rows = np.array([[float(v) for v in line.split("\t")[: 2 + 3 * len(names)]] for line in lines[5:] if line.strip()])
    xyz = rows[:, 2:].reshape(len(rows), len(names), 3)[..., [2, 0, 1]]  # Y-up trc -> Z-up world
    out = np.full((len(rows), skeleton.NUM_JOINTS, 3), np.nan)
    for n, name in enumerate(names):
        if name in TRC_TO_SKELETON:
            out[:, skeleton.JOINT_INDEX[TRC_TO_SKELETON[name]]] = xyz[:, n]
    return out, np.isfinite(out[0]).all(-1)


def undistorted(frame: KeypointFrame, cam: Camera, dist: np.ndarray) -> list[PersonKeypoints]:
    people = []
    for p in frame.people:
        xy = p.xy()
        seen = p.conf() > 0
        xy[seen] = undistort_points(xy[seen], cam.K, dist)
        people.append(p.model_copy(update={"joints": xy.tolist()}))
    return people


def main_person(people: list[PersonKeypoints], cam: Camera, truth: np.ndarray, mask: np.ndarray) -> int | None:
    """Index of the detection nearest the projected truth (evaluation only)."""
    proj = cam.project(truth)
    best, best_err = None, np.inf
    for k, p in enumerate(people):
        seen = (p.conf() > 0) & mask
        if seen.sum() < 4:
            continue
        err = float(np.median(np.linalg.norm(p.xy()[seen] - proj[seen], axis=-1)))
        if err < best_err:
            best, best_err = k, err
    return best if best_err < 100 else None


def to_world(joints: np.ndarray, frame: str, cam: Camera) -> np.ndarray:
    return joints if frame == "world" else cam.to_world(joints)


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    root = Path(args.root)
    cams = load_cameras(root / "S00_Calibration" / "Calib_qualisys.toml")
    truth_all, mask = load_trc(root / TRIAL / "pose-3d" / "S00_P00_T01_BalancingTrial_0-100.trc")
    n_frames = truth_all.shape[0]
    instants = np.linspace(0, n_frames - 1, args.frames).round().astype(int).tolist()
    pairs = [tuple(int(x) for x in p.split("-")) for p in args.pairs.split(",")]
    model = AnnyBody(AnnyConfig(cache_dir=Path(args.anny_cache) if args.anny_cache else None))
    people = {
        (c, f): undistorted(parse_openpose(root / TRIAL / "pose" / f"cam{c:02d}_json" / f"cam{c:02d}.{f:04d}.json"), *cams[c])
        for c in cams
        for f in instants
    }
    rows = []
    track_shape = None
    for mode in args.modes.split(","):
        cfg = multishot.MultiShotConfig(mode=mode, calibrated_bodies=args.calibrated_bodies)
        for a, b in pairs:
            held = [c for c in cams if c not in (a, b)]
            for f in instants:
                truth = truth_all[f]
                pa, pb = people[(a, f)], people[(b, f)]
                ia, ib = main_person(pa, cams[a][0], truth, mask), main_person(pb, cams[b][0], truth, mask)
                if ia is None or ib is None:
                    continue
                res = multishot.fit_shot_change(model, cams[a][0], pa, cams[b][0], pb, cfg)
                matches = reid.match(res.cost, args.threshold)
                pf = res.pair(ia, ib)
                joints = to_world(pf.joints_a, pf.frame, cams[a][0])
                row = {
                    "mode": mode, "pair": f"{a}-{b}", "frame": f, "candidates": len(pa) * len(pb),
                    "seconds": res.seconds, "seconds_per_pair": res.seconds / (len(pa) * len(pb)),
                    "mpjpe_mm": 1000 * float(metrics.mpjpe(joints, truth, mask)),
                    "pa_mpjpe_mm": 1000 * float(metrics.pa_mpjpe(joints, truth, mask)),
                    "cost": pf.cost, "height_m": pf.height_m,
                    "reid_correct": any(m.i == ia and m.j == ib for m in matches),
                    "matches": [(m.i, m.j, round(m.cost, 4)) for m in matches],
                    "cost_matrix": np.round(res.cost, 4).tolist(),
                }
                if mode == "calibrated":
                    tri = reid.triangulation_cost(cams[a][0], pa, cams[b][0], pb)
                    row["tri_cost_matrix"] = np.round(tri, 4).tolist()
                    row["tri_reid_correct"] = any(m.i == ia and m.j == ib for m in reid.match(tri, args.tri_threshold))
                if mode == "calibrated":
                    hits = total = 0
                    for c in held:
                        ph = people[(c, f)]
                        ih = main_person(ph, cams[c][0], truth, mask)
                        if ih is None:
                            continue
                        acc, n = metrics.pck(cams[c][0].project(pf.joints_a)[None], ph[ih].xy()[None], ph[ih].conf()[None], 0.5)
                        hits += acc * n
                        total += n
                    row["pck_heldout"] = hits / total if total else None
                    if track_shape is None:
                        track_shape = pf.params_a.shape.clone()
                rows.append(row)
                print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    mono = []
    if track_shape is not None and args.monocular:
        for ablation in args.monocular.split(","):
            for c in cams:
                sel = [(f, main_person(people[(c, f)], cams[c][0], truth_all[f], mask)) for f in instants]
                sel = [(f, k) for f, k in sel if k is not None]
                batch = [people[(c, f)][k] for f, k in sel]
                mcfg = MonocularConfig.ablation(ablation)
                fit = fit_monocular(model, [cams[c][0]] * len(batch), batch, track_shape.expand(len(batch), -1), mcfg)
                world = np.stack([to_world(j, fit.frame, cams[c][0]) for j in fit.joints])
                truth = truth_all[[f for f, _ in sel]]
                mono.append({
                    "ablation": ablation, "camera": c, "person_frames": len(batch),
                    "seconds_per_person_frame": fit.seconds / max(len(batch), 1),
                    "mpjpe_mm": 1000 * float(np.nanmean(metrics.mpjpe(world, truth, np.broadcast_to(mask, truth.shape[:2])))),
                    "pa_mpjpe_mm": 1000 * float(np.nanmean(metrics.pa_mpjpe(world, truth, np.broadcast_to(mask, truth.shape[:2])))),
                    "reproj_px": float(np.mean(fit.reproj_px)),
                })
                print(json.dumps(mono[-1]), flush=True)
    return {"rows": rows, "monocular": mono, "summary": summarise(rows, mono)}


def summarise(rows: list[dict], mono: list[dict]) -> dict:
    out: dict = {}
    for mode in sorted({r["mode"] for r in rows}):
        sel = [r for r in rows if r["mode"] == mode]
        pck = [r["pck_heldout"] for r in sel if r.get("pck_heldout") is not None]
        out[mode] = {
            "n": len(sel),
            "mpjpe_mm": float(np.mean([r["mpjpe_mm"] for r in sel])),
            "pa_mpjpe_mm": float(np.mean([r["pa_mpjpe_mm"] for r in sel])),
            "reid_accuracy": float(np.mean([r["reid_correct"] for r in sel])),
            "tri_reid_accuracy": float(np.mean([r["tri_reid_correct"] for r in sel])) if mode == "calibrated" else None,
            "seconds_per_pair": float(np.mean([r["seconds_per_pair"] for r in sel])),
            "pck_heldout": float(np.mean(pck)) if pck else None,
        }
    for ablation in sorted({m["ablation"] for m in mono}):
        sel = [m for m in mono if m["ablation"] == ablation]
        out[f"monocular/{ablation}"] = {
            "mpjpe_mm": float(np.mean([m["mpjpe_mm"] for m in sel])),
            "pa_mpjpe_mm": float(np.mean([m["pa_mpjpe_mm"] for m in sel])),
            "seconds_per_person_frame": float(np.mean([m["seconds_per_person_frame"] for m in sel])),
        }
    return out


def print_table(summary: dict) -> None:
    print(f"{'mode':<24}{'MPJPE mm':>10}{'PA-MPJPE':>10}{'PCK@0.5':>9}{'re-ID':>7}{'s/item':>8}")
    for key, s in summary.items():
        pck = s.get("pck_heldout")
        reid_acc = s.get("reid_accuracy")
        per = s.get("seconds_per_pair", s.get("seconds_per_person_frame"))
        print(
            f"{key:<24}{s['mpjpe_mm']:>10.1f}{s['pa_mpjpe_mm']:>10.1f}"
            f"{(f'{100 * pck:.1f}%' if pck is not None else '-'):>9}{(f'{100 * reid_acc:.0f}%' if reid_acc is not None else '-'):>7}{per:>8.3f}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(DEFAULT_ROOT))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--pairs", default="1-2,3-4,1-3,2-4")
    ap.add_argument("--modes", default="calibrated,partial,uncalibrated")
    ap.add_argument("--monocular", default="full,no_shape,no_camera", help="ablations to run ('' for none)")
    ap.add_argument("--threshold", type=float, default=0.15, help="no-match threshold on the pair cost")
    ap.add_argument("--tri-threshold", type=float, default=0.1, help="no-match threshold, triangulation baseline")
    ap.add_argument("--calibrated-bodies", choices=["glob", "shared"], default="glob")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--anny-cache", default=None)
    ap.add_argument("--out", default=None, help="write the rows and summary as JSON here")
    args = ap.parse_args()
    if not Path(args.root).is_dir():
        sys.exit(f"pose2sim data not found at {args.root}")
    t0 = time.perf_counter()
    result = run(args)
    result["seconds_total"] = time.perf_counter() - t0
    result["args"] = vars(args)
    print_table(result["summary"])
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
