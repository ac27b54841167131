"""Benchmark the human fitting on pose2sim_lab: two calibrated cameras at one instant as a shot change.

Multi-shot rows: for each instant and camera pair (a, b), every candidate pair of detections is fitted
in one batch (calibrated / partial: intrinsics only / uncalibrated: heuristic focal), the Hungarian
match is checked, and the main person's fitted joints (camera-frame fits are put in the world with
a's true extrinsics) are compared with the Pose2Sim-triangulated .trc markers (world = (trcZ, trcX,
trcY)): MPJPE, root-relative MPJPE (mid-hips subtracted: the fair comparison for the modes that
cannot know absolute depth) and PA-MPJPE, and PCK@0.5 (torso diameter) of the body projected into the two held-out
cameras against their OpenPose detections. `2-view DLT` is the direct triangulation of the same two
detections, the reference a body model has to beat.

Monocular rows (the contextual ablation): instant f in camera a fitted alone (shape from the
calibrated pair fit at the previous evaluated instant), projected into camera b at the same instant
(the frame after the shot change): cross-shot PCK@0.5 against b's detection. Rows: full context,
no camera (heuristic focal, camera frame; scored through a's true extrinsics), no shape (free),
no structure, no context. pose2sim has no NeRF: the structure rows use a density grid made solid
below the lab floor (z < 0, Qualisys world) — the one piece of scene geometry known here.

What the reference is: the .trc is Pose2Sim's triangulation of these same OpenPose BODY_25B detections
from all 4 views, with its outlier rejection (per joint: views with likelihood < 0.3 left out, then
views dropped while the mean reprojection error is above 15 px; raw, distorted pixels; all as the
session's Config.toml says), not marker truth. `reference_check` re-does that triangulation and prints
how close it comes to the .trc (the same to float precision in all but one frame) and how often each
camera's detection was dropped (cam 3 about one in four). A two-view fit only has the pair's
detections, including the ones the 4-view reference dropped as more than 15 px off; the `split by the
reference` table gives the MPJPE separately over the joints whose detections in both views the
reference kept and over the others (rebuilt from the held-out views, or interpolated): an oracle split
for diagnosis, not a method. `--reference-inliers` fits with the dropped detections hidden (the same
oracle as an input). `pair bias` (|mean over instants of the mean joint error vector|) is the part of
a pair's error that is one constant offset of the whole body; `camera agreement` gives each camera's
median pixel offset from a plain 4-view DLT of all the detections (the cameras do not agree exactly).
Markers used (19): nose, shoulders, elbows, wrists, hips, knees, ankles, big toes, small toes, heels.
The .trc Neck and Head (top) have no joint in the 23-joint skeleton and are left out.

Keypoints (`--keypoints`): `detect` (default) runs the product's own front end (person boxes, BlazePose per
masked crop, left/right check against the track: services/humans/keypoints) on every frame of the four
videos, one sequence per camera, and fits those; `openpose` fits the OpenPose files (the second row). The
front end's left/right swap rate per camera is judged against the reference OpenPose labelling.

    python bench/humans/pose2sim.py --frames 20 --out bench/results/humans_pose2sim.json
    python bench/humans/pose2sim.py --modes calibrated --monocular '' --detections /tmp/p2s_det.json   # own detector
    python bench/humans/pose2sim.py --modes calibrated --monocular '' --keypoints openpose              # OpenPose input
    python bench/humans/pose2sim.py --modes calibrated --monocular '' --pairs 1-2,3-4   # quicker
    python bench/humans/pose2sim.py --modes calibrated --monocular '' --reference-inliers --out /tmp/inliers.json
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from evaluation.humans import metrics  # noqa: E402
from services.humans.fit import multishot  # noqa: E402
from services.humans import reid, skeleton  # noqa: E402
from services.humans.body.anny import AnnyBody, AnnyConfig  # noqa: E402
from services.humans.cameras import Camera, triangulate_dlt, undistort_points  # noqa: E402
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints  # noqa: E402
from services.humans.keypoints.io import parse_openpose  # noqa: E402
from services.humans.fit.config import MonocularConfig  # noqa: E402
from services.humans.fit.monocular import fit_monocular  # noqa: E402
from services.humans.fit.structure import StructureTerm  # noqa: E402
from shared.geometry.density_grid import DensityGrid  # noqa: E402
from bench.common import SHARED_DATA, write_result

DEFAULT_ROOT = SHARED_DATA / "pose2sim_lab/Pose2Sim/S00_Demo_Session"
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


def floor_grid(z_floor: float = 0.0, voxel_m: float = 0.05) -> DensityGrid:
    """A density grid that is solid below the lab floor (z < z_floor, Qualisys world Z up) and free above:
    pose2sim has no NeRF, so the structure term is exercised against the one surface known to exist."""
    grid = DensityGrid.from_box(np.array([-4.0, -4.0, -0.5]), np.array([4.0, 4.0, 2.5]), voxel_m)
    z = grid.voxel_centers_world()[:, 2].reshape(grid.sigma.shape)
    return DensityGrid.create(np.where(z < z_floor, 200.0, 0.0).astype(np.float32), grid.world_to_grid)


def triangulated(views: list[tuple[Camera, PersonKeypoints]]) -> np.ndarray:
    """The detections' joints triangulated by DLT [23,3] (two views: the no-model reference)."""
    P = np.stack([cam.P for cam, _ in views])
    return triangulate_dlt(np.broadcast_to(P, (skeleton.NUM_JOINTS, *P.shape)), np.stack([p.xy() for _, p in views], 1),
                           np.stack([p.conf() for _, p in views], 1))


@dataclasses.dataclass(frozen=True)
class TriangulationSettings:
    """The [triangulation] settings the .trc was made with (the session's Config.toml)."""

    threshold_px: float
    min_likelihood: float
    min_cameras: int
    undistort_points: bool

    @staticmethod
    def load(config_toml: Path) -> "TriangulationSettings":
        t = tomllib.loads(config_toml.read_text())["triangulation"]
        return TriangulationSettings(float(t["reproj_error_threshold_triangulation"]),
                                     float(t["likelihood_threshold_triangulation"]), int(t["min_cameras_for_triangulation"]),
                                     bool(t.get("undistort_points", False)))


def pose2sim_triangulation(
    views: dict[int, tuple[Camera, PersonKeypoints]], settings: TriangulationSettings
) -> tuple[np.ndarray, list[tuple[int, ...]]]:
    """Pose2Sim's triangulation of one person, re-implemented to check what the reference is: per joint,
    likelihood-weighted DLT over the views with likelihood >= `min_likelihood`; while the mean
    reprojection error is above `threshold_px`, the best subset with one view fewer; NaN when
    `min_cameras` views still miss it (the .trc interpolates those instants).
    Returns the joints [23,3] and, per joint, the views kept."""
    out = np.full((skeleton.NUM_JOINTS, 3), np.nan)
    kept: list[tuple[int, ...]] = [()] * skeleton.NUM_JOINTS
    for j in range(skeleton.NUM_JOINTS):
        usable = [c for c, (_, p) in views.items() if p.conf()[j] >= settings.min_likelihood]
        for k in range(len(usable), max(settings.min_cameras, 2) - 1, -1):
            subsets = itertools.combinations(usable, k)
            err, X, sub = min((_subset_triangulation(views, sub, j) for sub in subsets), key=lambda t: t[0])
            if err <= settings.threshold_px:
                out[j], kept[j] = X, sub
                break
    return out, kept


def _subset_triangulation(views: dict[int, tuple[Camera, PersonKeypoints]], sub: tuple[int, ...], j: int):
    P = np.stack([views[c][0].P for c in sub])
    xy = np.stack([views[c][1].xy()[j] for c in sub])
    X = triangulate_dlt(P, xy, np.array([views[c][1].conf()[j] for c in sub]), normalise_rows=False)
    err = float(np.mean([np.linalg.norm(views[c][0].project(X) - x) for c, x in zip(sub, xy)]))
    return err, X, sub


def reference_check(cams: dict, detections: dict, truth_all: np.ndarray, mask: np.ndarray, settings: TriangulationSettings
                    ) -> tuple[dict, dict]:
    """Re-triangulate every frame as Pose2Sim does (from `detections`: raw or undistorted pixels, as
    `settings.undistort_points` says) and compare with the .trc. Returns the comparison and, per
    (frame, camera), the joints whose detection the reference kept."""
    dists, undefined = [], 0
    kept_by: dict[tuple[int, int], np.ndarray] = {}
    dropped = {c: [0, 0] for c in cams}  # camera -> [dropped, usable detections]
    for f in range(truth_all.shape[0]):
        views = {c: (cams[c][0], detections[(c, f)][i]) for c in cams
                 if (i := main_person(detections[(c, f)], cams[c][0], truth_all[f], mask)) is not None}
        X, kept = pose2sim_triangulation(views, settings)
        for c in cams:
            kept_by[(f, c)] = np.array([c in kept[j] for j in range(skeleton.NUM_JOINTS)])
        for j in np.flatnonzero(mask):
            if np.isfinite(X[j]).all():
                dists.append(float(np.linalg.norm(X[j] - truth_all[f, j])))
            else:
                undefined += 1
            for c, (_, p) in views.items():
                if p.conf()[j] >= settings.min_likelihood:
                    dropped[c][1] += 1
                    dropped[c][0] += int(c not in kept[j])
    d = 1000 * np.array(dists)
    if not len(d):
        raise SystemExit("the re-done triangulation defines no point: is the .trc from these detections?")
    return {
        "median_mm": float(np.median(d)), "p99_mm": float(np.percentile(d, 99)), "max_mm": float(d.max()),
        "joint_instants": len(d), "over_1mm": int((d > 1.0).sum()), "undefined": undefined,
        "dropped_share_by_camera": {c: n / max(total, 1) for c, (n, total) in dropped.items()},
        "settings": dataclasses.asdict(settings),
    }, kept_by


def reference_inliers(people: list[PersonKeypoints], cam: Camera, kept: np.ndarray, truth: np.ndarray, mask: np.ndarray
                      ) -> list[PersonKeypoints]:
    """The detections with the main person's joints that the reference dropped unseen (confidence 0):
    the diagnostic `--reference-inliers`, which tells the fit what only the held-out views reveal."""
    i = main_person(people, cam, truth, mask)
    if i is None:
        return people
    hide = mask & ~kept
    update = {"confidence": np.where(hide, 0.0, people[i].conf()).tolist(),
              "joints": np.where(hide[:, None], 0.0, people[i].xy()).tolist()}  # unseen joints are 0, as parsed ones
    return [p.model_copy(update=update) if k == i else p for k, p in enumerate(people)]


def camera_agreement(cams: dict, people: dict, truth_all: np.ndarray, mask: np.ndarray, n_frames: int) -> dict[int, list[float]]:
    """Per camera, the median over frames of its detections' median offset (pixels) from the 4-view DLT of
    all cameras' detections, projected: cameras that agree with each other leave ~0; a constant offset is
    what any two-view estimate inherits and a 4-view compromise such as the .trc spreads over the views."""
    offsets: dict[int, list[np.ndarray]] = {c: [] for c in cams}
    for f in range(n_frames):
        views = {c: people[(c, f)][i] for c in cams
                 if (i := main_person(people[(c, f)], cams[c][0], truth_all[f], mask)) is not None}
        if len(views) < len(cams):
            continue
        X = triangulated([(cams[c][0], p) for c, p in views.items()])
        for c, p in views.items():
            good = mask & np.isfinite(X).all(-1) & (p.conf() > 0.3)
            offsets[c].append(np.median(p.xy()[good] - cams[c][0].project(X[good]), 0))
    return {c: np.median(np.array(v), 0).round(1).tolist() for c, v in offsets.items() if v}


def root_relative(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float:
    """MPJPE after subtracting each skeleton's mid-hip (the usual protocol when absolute depth is unknown)."""
    hips = [skeleton.JOINT_INDEX["left_hip"], skeleton.JOINT_INDEX["right_hip"]]
    return float(metrics.mpjpe(pred - pred[hips].mean(0), truth - truth[hips].mean(0), mask))


def heldout_pck(joints_world: np.ndarray, cams: dict, held: list[int], people: dict, f: int, truth, mask) -> float | None:
    hits = total = 0
    for c in held:
        ph = people[(c, f)]
        ih = main_person(ph, cams[c][0], truth, mask)
        if ih is None:
            continue
        acc, n = metrics.pck(cams[c][0].project(joints_world)[None], ph[ih].xy()[None], ph[ih].conf()[None], 0.5)
        hits += acc * n
        total += n
    return hits / total if total else None


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    root = Path(args.root)
    cams = load_cameras(root / "S00_Calibration" / "Calib_qualisys.toml")
    truth_all, mask = load_trc(root / TRIAL / "pose-3d" / "S00_P00_T01_BalancingTrial_0-100.trc")
    n_frames = truth_all.shape[0]
    instants = np.linspace(0, n_frames - 1, args.frames).round().astype(int).tolist()
    pairs = [tuple(int(x) for x in p.split("-")) for p in args.pairs.split(",")]
    model = AnnyBody(AnnyConfig(cache_dir=Path(args.anny_cache) if args.anny_cache else None))
    frames = {(c, f): parse_openpose(root / TRIAL / "pose" / f"cam{c:02d}_json" / f"cam{c:02d}.{f:04d}.json")
              for c in cams for f in range(n_frames)}
    people = {key: undistorted(frame, *cams[key[0]]) for key, frame in frames.items()}
    settings = TriangulationSettings.load(root / "Config.toml")
    detections = people if settings.undistort_points else {key: frame.people for key, frame in frames.items()}
    reference, kept_by = reference_check(cams, detections, truth_all, mask, settings)
    inputs = people  # what the fits see; held-out PCK is always scored against all detections
    front_end: dict = {}
    if args.keypoints == "detect":
        own, front_end = detect_videos(root / TRIAL / "videos", cams, n_frames, args)
        inputs = {key: undistorted(frame, *cams[key[0]]) for key, frame in own.items()}
        front_end["swaps"] = swap_rates(inputs, people, cams, truth_all, mask)
    if args.reference_inliers:
        inputs = {(c, f): reference_inliers(ppl, cams[c][0], kept_by[(f, c)], truth_all[f], mask) for (c, f), ppl in people.items()}
    rows = []
    shapes: dict[tuple[int, int], torch.Tensor] = {}  # (pair, instant) -> calibrated shape (for the monocular rows)
    modes = [m for m in args.modes.split(",") if m]
    for mode in modes:
        cfg = multishot.MultiShotConfig(mode=mode, calibrated_bodies=args.calibrated_bodies)
        for a, b in pairs:
            held = [c for c in cams if c not in (a, b)]
            for f in instants:
                truth = truth_all[f]
                pa, pb = inputs[(a, f)], inputs[(b, f)]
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
                    "root_mpjpe_mm": 1000 * root_relative(joints, truth, mask),
                    "mean_error_mm": (1000 * (joints - truth)[mask].mean(0)).tolist(),  # world xyz, for the pair bias
                    "cost": pf.cost, "height_m": pf.height_m,
                    "reid_correct": any(m.i == ia and m.j == ib for m in matches),
                    "matches": [(m.i, m.j, round(m.cost, 4)) for m in matches],
                    "cost_matrix": np.round(res.cost, 4).tolist(),
                    "pck_heldout": heldout_pck(joints, cams, held, people, f, truth, mask),
                }
                if mode == "calibrated":
                    tri = reid.triangulation_cost(cams[a][0], pa, cams[b][0], pb)
                    row["tri_cost_matrix"] = np.round(tri, 4).tolist()
                    row["tri_reid_correct"] = any(m.i == ia and m.j == ib for m in reid.match(tri, args.tri_threshold))
                    dlt = triangulated([(cams[a][0], pa[ia]), (cams[b][0], pb[ib])])
                    row["tri2_mpjpe_mm"] = 1000 * float(metrics.mpjpe(dlt, truth, mask & np.isfinite(dlt).all(-1)))
                    # The joints whose detections in *both* views the reference kept (the rest it built from the
                    # held-out views): an oracle split, to show where the two-view error comes from.
                    both = mask & kept_by[(f, a)] & kept_by[(f, b)]
                    row["kept_joints"], row["dropped_joints"] = int(both.sum()), int((mask & ~both).sum())
                    if both.any():
                        row["kept_mpjpe_mm"] = 1000 * float(metrics.mpjpe(joints, truth, both))
                        row["tri2_kept_mpjpe_mm"] = 1000 * float(metrics.mpjpe(dlt, truth, both & np.isfinite(dlt).all(-1)))
                    if (dropped := mask & ~both).any():
                        row["dropped_mpjpe_mm"] = 1000 * float(metrics.mpjpe(joints, truth, dropped))
                    shapes[((a, b), f)] = pf.params_a.shape[0].clone()
                rows.append(row)
                print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()
                                  if k not in ("cost_matrix", "tri_cost_matrix")}), flush=True)
    mono = monocular_rows(args, model, cams, inputs, people, truth_all, mask, instants, pairs, shapes)
    summary = summarise(rows, mono)
    summary["camera_offset_px"] = camera_agreement(cams, people, truth_all, mask, n_frames)
    summary["reference"] = reference
    summary["keypoints"] = args.keypoints
    summary["front_end"] = front_end
    return {"rows": rows, "monocular": mono, "summary": summary}


def detect_videos(videos: Path, cams: dict, n_frames: int, args: argparse.Namespace) -> tuple[dict, dict]:
    """The product's own front end (KeypointDetector, stage defaults) on every frame of each camera's
    video, in order (one sequence per camera, as the stage sees a shot); raw (distorted) pixels.
    `--detections` caches them as JSON (the front end is the slow part)."""
    import cv2

    cache = Path(args.detections) if args.detections else None
    if cache is not None and cache.is_file():
        data = json.loads(cache.read_text())
        return ({(c, f): KeypointFrame.model_validate(data["frames"][f"{c}/{f}"]) for c in cams for f in range(n_frames)},
                data["timing"])
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.sources import KeypointDetector

    cv2.setNumThreads(args.threads)
    conf = KeypointsConfig()
    conf = conf.model_copy(update={"detector": conf.detector.model_copy(update={"num_threads": args.threads})})
    out: dict[tuple[int, int], KeypointFrame] = {}
    with KeypointDetector(conf) as kd:
        for c in cams:
            kd.new_sequence()
            cap = cv2.VideoCapture(str(videos / f"cam{c:02d}.mp4"))
            for f in range(n_frames):
                ok, bgr = cap.read()
                if not ok:
                    raise SystemExit(f"cam{c:02d}.mp4 has no frame {f}")
                out[(c, f)] = kd.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"cam{c:02d}/{f:04d}")
            cap.release()
        t = kd.timing
        timing = {"frames": t.frames, "seconds_per_frame": t.per_frame_s, "boxes_s_per_frame": t.boxes_s / max(t.frames, 1),
                  "skipped": sum(len(fr.skipped) for fr in out.values()),
                  "frames_without_person": sum(not fr.people for fr in out.values())}
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({"frames": {f"{c}/{f}": fr.model_dump() for (c, f), fr in out.items()}, "timing": timing}))
    return out, timing


def swap_rates(inputs: dict, reference: dict, cams: dict, truth_all: np.ndarray, mask: np.ndarray) -> dict:
    """Per camera: frames whose main detection has its arms or legs left/right swapped, judged against the
    reference OpenPose detection of the same frame (the part's mirrored labelling lies nearer it than the
    labelling as given), out of the frames where both have the main person; the frames listed."""
    from services.humans.keypoints.laterality import PARTS

    out = {}
    for c in cams:
        swapped, total = [], 0
        for f in range(truth_all.shape[0]):
            i = main_person(inputs[(c, f)], cams[c][0], truth_all[f], mask)
            r = main_person(reference[(c, f)], cams[c][0], truth_all[f], mask)
            if i is None or r is None:
                continue
            total += 1
            p, q = inputs[(c, f)][i], reference[(c, f)][r]
            for part in ("arms", "legs"):
                joints = [j for pair in PARTS[part] for j in pair]
                seen = [j for j in joints if p.conf()[j] > 0 and p.conf()[skeleton.FLIP[j]] > 0 and q.conf()[j] > 0.3]
                if len(seen) < 2:
                    continue
                as_is = np.linalg.norm(p.xy()[seen] - q.xy()[seen], axis=-1).mean()
                mirrored = np.linalg.norm(p.xy()[[skeleton.FLIP[j] for j in seen]] - q.xy()[seen], axis=-1).mean()
                if mirrored < as_is:
                    swapped.append(f)
                    break
        out[c] = {"swapped": len(swapped), "frames": total, "rate": len(swapped) / max(total, 1), "swapped_frames": swapped}
    return out


def monocular_rows(args, model, cams, inputs, people, truth_all, mask, instants, pairs, shapes) -> list[dict]:
    """Contextual monocular ablation: fit instant f in camera a alone, project into camera b (the other side
    of the shot change, same instant) and score PCK@0.5 against b's detection. The track shape is the
    calibrated pair fit of (a, b) at the *previous* evaluated instant (the nearest other shot change);
    without camera the camera-frame body is put in the world with a's true extrinsics for scoring."""
    if not args.monocular or not shapes:
        return []
    structure = StructureTerm(floor_grid())  # used by the rows whose config keeps structure and camera on
    out = []
    for ablation in args.monocular.split(","):
        mcfg = MonocularConfig.ablation(ablation)
        for a, b in pairs:
            sel = []
            for n, f in enumerate(instants):
                ia = main_person(people[(a, f)], cams[a][0], truth_all[f], mask)
                ib = main_person(people[(b, f)], cams[b][0], truth_all[f], mask)
                prev = instants[n - 1] if n > 0 else instants[1]
                if ia is not None and ib is not None and ((a, b), prev) in shapes:
                    sel.append((f, ia, ib, shapes[((a, b), prev)]))
            if not sel:
                continue
            batch = [inputs[(a, f)][ia] for f, ia, _, _ in sel]
            shape = torch.stack([s for *_, s in sel])
            fit = fit_monocular(model, [cams[a][0]] * len(batch), batch, shape, mcfg, structure=structure)
            world = np.stack([to_world(j, fit.frame, cams[a][0]) for j in fit.joints])
            truth = truth_all[[f for f, *_ in sel]]
            m = np.broadcast_to(mask, truth.shape[:2])
            proj = np.stack([cams[b][0].project(w) for w in world])
            gt = [people[(b, f)][ib] for f, _, ib, _ in sel]
            pck, n_joints = metrics.pck(proj, np.stack([g.xy() for g in gt]), np.stack([g.conf() for g in gt]), 0.5)
            out.append({
                "ablation": ablation, "pair": f"{a}-{b}", "person_frames": len(batch),
                "seconds_per_person_frame": fit.seconds / max(len(batch), 1),
                "cross_shot_pck": pck, "pck_joints": n_joints,
                "mpjpe_mm": 1000 * float(np.nanmean(metrics.mpjpe(world, truth, m))),
                "pa_mpjpe_mm": 1000 * float(np.nanmean(metrics.pa_mpjpe(world, truth, m))),
                "reproj_px": float(np.mean(fit.reproj_px)),
                "structure_inside": None if fit.structure_inside is None else float(np.mean(fit.structure_inside)),
            })
            print(json.dumps(out[-1]), flush=True)
    return out


def _mean(values) -> float | None:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def _joint_weighted(rows: list[dict], key: str, weight: str) -> float | None:
    """A per-row MPJPE averaged over all the rows' joints (rows weigh by their number of joints)."""
    pairs = [(r[key], r[weight]) for r in rows if r.get(key) is not None]
    total = sum(w for _, w in pairs)
    return sum(v * w for v, w in pairs) / total if total else None


def reference_split(rows: list[dict]) -> dict:
    kept, dropped = sum(r["kept_joints"] for r in rows), sum(r["dropped_joints"] for r in rows)
    return {
        "kept_share": kept / max(kept + dropped, 1),
        "kept_mpjpe_mm": _joint_weighted(rows, "kept_mpjpe_mm", "kept_joints"),
        "tri2_kept_mpjpe_mm": _joint_weighted(rows, "tri2_kept_mpjpe_mm", "kept_joints"),
        "dropped_mpjpe_mm": _joint_weighted(rows, "dropped_mpjpe_mm", "dropped_joints"),
    }


def summarise(rows: list[dict], mono: list[dict]) -> dict:
    out: dict = {"multishot": {}, "multishot_by_pair": {}, "monocular": {}, "reference_split": {}}
    calibrated = [r for r in rows if r["mode"] == "calibrated"]
    for pair in dict.fromkeys(r["pair"] for r in calibrated):
        out["reference_split"][pair] = reference_split([r for r in calibrated if r["pair"] == pair])
    if calibrated:
        out["reference_split"]["all"] = reference_split(calibrated)
    for mode in dict.fromkeys(r["mode"] for r in rows):
        sel = [r for r in rows if r["mode"] == mode]
        out["multishot"][mode] = {
            "n": len(sel),
            "mpjpe_mm": _mean(r["mpjpe_mm"] for r in sel),
            "pa_mpjpe_mm": _mean(r["pa_mpjpe_mm"] for r in sel),
            "root_mpjpe_mm": _mean(r["root_mpjpe_mm"] for r in sel),
            "pck_heldout": _mean(r.get("pck_heldout") for r in sel),
            "reid_accuracy": _mean(r["reid_correct"] for r in sel),
            "tri_reid_accuracy": _mean(r.get("tri_reid_correct") for r in sel),
            "tri2_mpjpe_mm": _mean(r.get("tri2_mpjpe_mm") for r in sel),
            "seconds_per_pair": _mean(r["seconds_per_pair"] for r in sel),
        }
        for pair in dict.fromkeys(r["pair"] for r in sel):
            ps = [r for r in sel if r["pair"] == pair]
            out["multishot_by_pair"][f"{mode} {pair}"] = {
                "n": len(ps), "mpjpe_mm": _mean(r["mpjpe_mm"] for r in ps), "pa_mpjpe_mm": _mean(r["pa_mpjpe_mm"] for r in ps),
                "root_mpjpe_mm": _mean(r["root_mpjpe_mm"] for r in ps),
                "pck_heldout": _mean(r.get("pck_heldout") for r in ps), "tri2_mpjpe_mm": _mean(r.get("tri2_mpjpe_mm") for r in ps),
                # |mean over instants of the mean joint error|: the part of the error that is one
                # constant offset of the whole body for this camera pair (calibration / detector bias).
                "pair_bias_mm": float(np.linalg.norm(np.mean([r["mean_error_mm"] for r in ps], 0))),
            }
    for ablation in dict.fromkeys(m["ablation"] for m in mono):
        sel = [m for m in mono if m["ablation"] == ablation]
        hits = sum(m["cross_shot_pck"] * m["pck_joints"] for m in sel)
        out["monocular"][ablation] = {
            "person_frames": sum(m["person_frames"] for m in sel),
            "cross_shot_pck": hits / max(sum(m["pck_joints"] for m in sel), 1),
            "mpjpe_mm": _mean(m["mpjpe_mm"] for m in sel),
            "pa_mpjpe_mm": _mean(m["pa_mpjpe_mm"] for m in sel),
            "seconds_per_person_frame": _mean(m["seconds_per_person_frame"] for m in sel),
        }
    return out


def _fmt(v, spec: str, scale: float = 1.0) -> str:
    return "-" if v is None else format(scale * v, spec)


def print_table(summary: dict) -> None:
    print(f"\n{'multi-shot (world joints vs .trc)':<34}{'n':>4}{'MPJPE':>8}{'root-rel':>10}{'PA-MPJPE':>10}{'PCK@0.5 held-out':>18}"
          f"{'2-view DLT':>12}{'s/pair':>8}{'pair bias':>11}")
    for key, s in {**summary["multishot"], **summary["multishot_by_pair"]}.items():
        print(f"{key:<34}{s['n']:>4}{_fmt(s['mpjpe_mm'], '.1f'):>8}{_fmt(s['root_mpjpe_mm'], '.1f'):>10}{_fmt(s['pa_mpjpe_mm'], '.1f'):>10}"
              f"{_fmt(s['pck_heldout'], '.1f', 100):>17}%{_fmt(s.get('tri2_mpjpe_mm'), '.1f'):>12}"
              f"{_fmt(s.get('seconds_per_pair'), '.3f'):>8}{_fmt(s.get('pair_bias_mm'), '.1f'):>11}")
    fe = summary.get("front_end") or {}
    print(f"\nkeypoints fitted: {summary.get('keypoints')}")
    if fe:
        print(f"front end: {fe['seconds_per_frame']:.3f} s/frame over {fe['frames']} frames (machine shared), "
              f"{fe['frames_without_person']} frames without a person, {fe['skipped']} skipped detections")
        print("left/right swapped main detections per camera (vs the reference OpenPose labelling): "
              + ", ".join(f"cam {c} {s['swapped']}/{s['frames']}" for c, s in fe["swaps"].items()))
    ref = summary.get("reference")
    if ref:
        print(f"\n.trc vs Pose2Sim's triangulation re-done here: median {ref['median_mm']:.4f} mm, "
              f"p99 {ref['p99_mm']:.2f} mm, max {ref['max_mm']:.1f} mm over {ref['joint_instants']} joint-instants, "
              f"{ref['over_1mm']} over 1 mm "
              f"({ref['undefined']} undefined: interpolated in the .trc)")
        print(f"  share of each camera's detections (likelihood >= {ref['settings']['min_likelihood']}) the reference dropped: "
              + ", ".join(f"cam {c} {100 * v:.0f}%" for c, v in ref["dropped_share_by_camera"].items()))
    if summary.get("reference_split"):
        print(f"\n{'calibrated, split by the reference':<36}{'kept share':>11}{'MPJPE kept':>12}{'2-view DLT kept':>17}{'MPJPE dropped':>15}")
        for key, s in summary["reference_split"].items():
            print(f"{key:<36}{_fmt(s['kept_share'], '.1f', 100):>10}%{_fmt(s['kept_mpjpe_mm'], '.1f'):>12}"
                  f"{_fmt(s['tri2_kept_mpjpe_mm'], '.1f'):>17}{_fmt(s['dropped_mpjpe_mm'], '.1f'):>15}")
    print("\ncamera agreement: median offset (px) of each camera's detections from the 4-view DLT of all of them")
    for c, (du, dv) in summary["camera_offset_px"].items():
        print(f"  cam {c}: ({du:+.1f}, {dv:+.1f})")
    if summary["monocular"]:
        print(f"\n{'monocular ablation':<20}{'n':>5}{'cross-shot PCK@0.5':>20}{'MPJPE':>8}{'PA-MPJPE':>10}{'s/person-frame':>16}")
        for key, s in summary["monocular"].items():
            print(f"{key:<20}{s['person_frames']:>5}{_fmt(s['cross_shot_pck'], '.1f', 100):>19}%{_fmt(s['mpjpe_mm'], '.1f'):>8}"
                  f"{_fmt(s['pa_mpjpe_mm'], '.1f'):>10}{_fmt(s['seconds_per_person_frame'], '.3f'):>16}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", default=str(DEFAULT_ROOT))
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--pairs", default="1-2,1-3,1-4,2-3,2-4,3-4")
    ap.add_argument("--modes", default="calibrated,partial,uncalibrated")
    ap.add_argument("--monocular", default="full,no_camera,no_shape,no_structure,no_context",
                    help="monocular ablation rows ('' for none); needs the calibrated mode")
    ap.add_argument("--threshold", type=float, default=0.1, help="no-match threshold on the pair cost (the stage default)")
    ap.add_argument("--tri-threshold", type=float, default=0.1, help="no-match threshold, triangulation baseline")
    ap.add_argument("--calibrated-bodies", choices=["glob", "shared"], default="glob")
    ap.add_argument("--reference-inliers", action="store_true",
                    help="diagnostic: hide the detections the .trc's own triangulation dropped (uses the held-out views)")
    ap.add_argument("--keypoints", choices=["detect", "openpose"], default="detect",
                    help="what the fits see: the product's own front end on the videos (default) or the OpenPose files")
    ap.add_argument("--detections", default=None, help="JSON cache of the detect front end's keypoints (read if present)")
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
    write_result(result, args.out, "humans_pose2sim")


if __name__ == "__main__":
    main()
