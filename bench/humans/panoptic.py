"""Benchmark re-identification across a calibrated shot change on panoptic_5view (CMU Panoptic).

5 synchronized, calibrated HD cameras x 5 instants, three people. Every camera pair at the same instant
stands for a shot change (10 pairs x 5 instants = 50 shot changes). Keypoints come from the stage's own
detector (SSDLite boxes + the whole-frame BlazePose box, BlazePose per box), undistorted with each
camera's distortion (k1 k2 p1 p2 k3); calibration t is in cm and converted to metres.

Ground-truth identities (the data has no body annotation for these images) come from consistent
triangulation over all 5 views, per instant:
  1. every tuple choosing one detection or none in each view, with at least `--gt-min-views` (3) views,
     is triangulated joint by joint (DLT over the views that see the joint, >= 2 of them, at least 8
     joints) and reprojected into each of its views;
  2. a tuple's error is the worst view's median joint error divided by that detection's size (the
     larger box side); tuples under `--gt-max-error` (0.08) are consistent;
  3. consistent tuples are taken greedily, most views first, then lowest error, never reusing a
     detection. Each accepted tuple is one person.
Detections in no accepted tuple (a person seen by fewer than 3 cameras, a false or garbled detection)
are *unverified*: pairs involving one are left out of the scores, and how many predicted matches were
left out so is reported. The 3-view agreement makes a wrong identity very unlikely (two different people
do not reproject consistently into three calibrated views); the verified people per instant are printed.

Scores: precision / recall / F1 of the predicted cross-view pairs against the ground-truth pairs, summed
over all 50 shot changes, for (a) the Hungarian matching on the stage's cost, the calibrated multi-shot
fit cost made occlusion-aware (`reid.occlusion_aware_cost`, what identity.py matches; no-match threshold
`--threshold`), (a') the same without the occlusion step (the plain multi-shot cost), and (b) the
baseline: Hungarian on the keypoint-triangulation cost (`reid.triangulation_cost`, threshold
`--tri-threshold`). All are also swept over thresholds. Timing: seconds per candidate pair of the
batched multi-shot fit.

Monocular head position (`--monocular`, on by default): every verified person in every view it is
verified in is fitted monocularly by the stage's fit (that view's calibrated camera, shape free: no
shot change here, no structure term) with the support surfaces, and its head (the mean of the seen
face joints of the body) is compared with the reference head: the face joints triangulated over all
the person's views. Panoptic's floor is derived, not given: the foot joints (ankles, heels, toes) of
the verified people of the *other* four instants, triangulated over their views, make a point set
that `support.from_points` turns into a floor (gravity from the cameras' mean up), so no instant's
floor comes from its own people. Rows: with that floor, and without any support (depth from body size).

    python bench/humans/panoptic.py --out bench/results/humans_panoptic.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from services.humans.fit import multishot  # noqa: E402
from services.humans.fit import support as supports  # noqa: E402
from services.humans.fit.config import MonocularConfig  # noqa: E402
from services.humans.fit.init import CONTACT_JOINTS  # noqa: E402
from services.humans.fit.monocular import fit_monocular  # noqa: E402
from services.humans import reid, skeleton  # noqa: E402
from services.humans.body.anny import AnnyBody, AnnyConfig  # noqa: E402
from services.humans.cameras import Camera, triangulate_dlt, undistort_points  # noqa: E402
from services.humans.config import HumansStageConfig  # noqa: E402
from services.humans.keypoints.sources import KeypointDetector  # noqa: E402
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints  # noqa: E402
from bench.common import write_result

DEMO = Path(__file__).resolve().parents[3] / "shared/data/panoptic_5view/tests/data/panoptic_body3d/demo"
CAMERAS = ("00_03", "00_06", "00_12", "00_13", "00_23")
INSTANTS = ("00004500", "00005514", "00006859", "00009348", "00013007")


def load_cameras(path: Path) -> dict[str, tuple[Camera, np.ndarray]]:
    data = json.loads(path.read_text())
    out = {}
    for c in data["cameras"]:
        if c["name"] in CAMERAS:
            w, h = c["resolution"]
            cam = Camera(np.array(c["K"], float), np.array(c["R"], float), np.array(c["t"], float).reshape(3) / 100.0, w, h, c["name"])
            out[c["name"]] = (cam, np.array(c["distCoef"], float))
    return out


def detect_all(cams: dict, threads: int) -> tuple[dict[tuple[str, str], KeypointFrame], dict]:
    conf = HumansStageConfig().keypoints
    conf = conf.model_copy(update={"detector": conf.detector.model_copy(update={"num_threads": threads})})
    frames = {}
    with KeypointDetector(conf) as kd:
        for cam in CAMERAS:
            for inst in INSTANTS:
                bgr = cv2.imread(str(DEMO / cam / f"{cam}_{inst}.jpg"))
                frames[(cam, inst)] = kd.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"{cam}/{inst}")
        t = kd.timing
        timing = {"frames": t.frames, "seconds_per_frame": t.per_frame_s, "detector_boxes": t.detector_boxes,
                  "blazepose_boxes": t.blazepose_boxes}
    return frames, timing


def undistorted(frame: KeypointFrame, cam: Camera, dist: np.ndarray) -> list[PersonKeypoints]:
    out = []
    for p in frame.people:
        xy, seen = p.xy(), p.conf() > 0
        xy[seen] = undistort_points(xy[seen], cam.K, dist)
        out.append(p.model_copy(update={"joints": xy.tolist()}))
    return out


def consistent_people(cams: list[Camera], dets: list[list[PersonKeypoints]], min_views: int, max_error: float) -> list[dict[int, int]]:
    """Ground-truth people of one instant: {view: detection} tuples (module docstring)."""
    P = np.stack([c.P for c in cams])
    candidates = []
    options = [[None] + list(range(len(d))) for d in dets]
    for choice in itertools.product(*options):
        views = [v for v, d in enumerate(choice) if d is not None]
        if len(views) < min_views:
            continue
        xy = np.stack([dets[v][choice[v]].xy() for v in views], 1)  # [23,V,2]
        cf = np.stack([dets[v][choice[v]].conf() for v in views], 1)
        X = triangulate_dlt(np.broadcast_to(P[views], (skeleton.NUM_JOINTS, len(views), 3, 4)), xy, cf)
        ok = np.isfinite(X).all(-1)
        if ok.sum() < 8:
            continue
        worst = 0.0
        for k, v in enumerate(views):
            p = dets[v][choice[v]]
            seen = ok & (p.conf() > 0)
            in_front = cams[v].to_camera(X[seen])[:, 2] > 0
            if seen.sum() < 4 or not in_front.all():
                worst = np.inf
                break
            err = np.linalg.norm(cams[v].project(X[seen]) - p.xy()[seen], axis=-1) / p.scale()
            worst = max(worst, float(np.median(err)))
        if worst < max_error:
            candidates.append((-len(views), worst, {v: choice[v] for v in views}))
    candidates.sort(key=lambda c: (c[0], c[1]))
    used: set[tuple[int, int]] = set()
    people = []
    for _, _, tup in candidates:
        if any((v, d) in used for v, d in tup.items()):
            continue
        used |= set(tup.items())
        people.append(tup)
    return people


def triangulated(cams: list[Camera], dets: list[list[PersonKeypoints]], person: dict[int, int]) -> np.ndarray:
    """[23,3] joints of one verified person triangulated over its views (NaN where fewer than 2 see a joint)."""
    views = sorted(person)
    P = np.stack([cams[v].P for v in views])
    xy = np.stack([dets[v][person[v]].xy() for v in views], 1)
    cf = np.stack([dets[v][person[v]].conf() for v in views], 1)
    return triangulate_dlt(np.broadcast_to(P, (skeleton.NUM_JOINTS, len(views), 3, 4)), xy, cf)


def monocular_heads(model, cams: list[Camera], people_by_instant: dict[str, list[list[PersonKeypoints]]],
                    gt_by_instant: dict[str, list[dict[int, int]]]) -> list[dict]:
    """Head position error of monocular fits of every verified person-view (module docstring)."""
    face = list(skeleton.FACE)
    feet = {inst: np.concatenate([triangulated(cams, people_by_instant[inst], p)[list(CONTACT_JOINTS)] for p in gt]
                                 or [np.zeros((0, 3))])
            for inst, gt in gt_by_instant.items()}
    up = supports.cameras_up(cams)
    rows = []
    for inst, gt in gt_by_instant.items():
        others = np.concatenate([f for k, f in feet.items() if k != inst])
        floor = supports.from_points(others[np.isfinite(others).all(-1)], up, cameras=cams)
        dets = people_by_instant[inst]
        items = [(n, v) for n, p in enumerate(gt) for v in p]
        ref = [triangulated(cams, dets, gt[n])[face] for n in range(len(gt))]
        for label, support in (("floor", floor), ("none", None)):
            fit = fit_monocular(model, [cams[v] for _, v in items], [dets[v][gt[n][v]] for n, v in items], None,
                                MonocularConfig(use_shape=False, use_structure=False, use_support=True), support=support)
            for k, (n, v) in enumerate(items):
                ok = np.isfinite(ref[n]).all(-1)
                if not ok.any():
                    continue
                err = float(np.linalg.norm(fit.joints[k][face][ok].mean(0) - ref[n][ok].mean(0)))
                rows.append({"instant": inst, "person": n, "view": CAMERAS[v], "support": label, "head_error_m": err,
                             "floor_found": floor is not None,
                             "support_gap_m": None if fit.support_gap_m is None else float(fit.support_gap_m[k])})
    return rows


def score_pairs(pred: list[tuple[int, int]], verified_a: set[int], verified_b: set[int]) -> tuple[list[tuple[int, int]], int]:
    """Predicted pairs between verified detections, and how many were left out."""
    kept = [p for p in pred if p[0] in verified_a and p[1] in verified_b]
    return kept, len(pred) - len(kept)


def run(args: argparse.Namespace) -> dict:
    torch.set_num_threads(args.threads)
    cams = load_cameras(DEMO / "camera_parameters.json")
    t0 = time.perf_counter()
    raw, det_timing = detect_all(cams, args.threads)
    det_timing["total_s"] = time.perf_counter() - t0
    people = {k: undistorted(f, *cams[k[0]]) for k, f in raw.items()}
    model = AnnyBody(AnnyConfig(cache_dir=Path(args.anny_cache) if args.anny_cache else None))
    cfg = multishot.MultiShotConfig(mode="calibrated")
    rows, gt_summary, gt_all = [], [], {}
    for inst in INSTANTS:
        dets = [people[(c, inst)] for c in CAMERAS]
        gt = consistent_people([cams[c][0] for c in CAMERAS], dets, args.gt_min_views, args.gt_max_error)
        gt_all[inst] = gt
        gt_summary.append({"instant": inst, "detections": [len(d) for d in dets], "people": len(gt),
                           "views_per_person": [len(p) for p in gt]})
        print(json.dumps(gt_summary[-1]), flush=True)
        for u, v in itertools.combinations(range(len(CAMERAS)), 2):
            ca, cb = cams[CAMERAS[u]][0], cams[CAMERAS[v]][0]
            truth = {(p[u], p[v]) for p in gt if u in p and v in p}
            va = {p[u] for p in gt if u in p}
            vb = {p[v] for p in gt if v in p}
            res = multishot.fit_shot_change(model, ca, dets[u], cb, dets[v], cfg)
            occl = reid.occlusion_aware_cost(res, ca, dets[u], cb, dets[v], cfg.occlusion, cfg.reproj_cap, cfg.min_common_joints)
            tri = reid.triangulation_cost(ca, dets[u], cb, dets[v])
            rows.append({
                "instant": inst, "pair": f"{CAMERAS[u]}-{CAMERAS[v]}", "M": len(dets[u]), "N": len(dets[v]),
                "seconds": res.seconds, "truth": sorted(truth), "verified_a": sorted(va), "verified_b": sorted(vb),
                "fit_cost": np.where(np.isfinite(res.cost), res.cost, -1).round(4).tolist(),
                "stage_cost": np.where(np.isfinite(occl), occl, -1).round(4).tolist(),
                "tri_cost": np.where(np.isfinite(tri), tri, -1).round(4).tolist(),
            })
    out = {"detection": det_timing, "ground_truth": gt_summary, "rows": rows}
    if args.monocular:
        cam_list = [cams[c][0] for c in CAMERAS]
        out["monocular"] = monocular_heads(model, cam_list, {i: [people[(c, i)] for c in CAMERAS] for i in INSTANTS}, gt_all)
    return out


def evaluate(rows: list[dict], key: str, threshold: float) -> dict:
    tp = pred_n = true_n = left_out = 0
    for r in rows:
        cost = np.array(r[key], float).reshape(r["M"], r["N"])
        cost = np.where(cost < 0, np.inf, cost)
        pred = [(m.i, m.j) for m in reid.match(cost, threshold)]
        kept, out = score_pairs(pred, set(r["verified_a"]), set(r["verified_b"]))
        truth = set(map(tuple, r["truth"]))
        tp += len(set(kept) & truth)
        pred_n += len(kept)
        true_n += len(truth)
        left_out += out
    p = tp / pred_n if pred_n else 1.0
    rc = tp / true_n if true_n else 1.0
    f1 = 2 * p * rc / (p + rc) if p + rc else 0.0
    return {"threshold": threshold, "precision": p, "recall": rc, "f1": f1, "true_positives": tp, "predicted": pred_n,
            "actual": true_n, "unverified_matches_left_out": left_out}


def summarise(result: dict, args: argparse.Namespace) -> dict:
    rows = result["rows"]
    pairs = sum(r["M"] * r["N"] for r in rows)
    out = {
        "stage": evaluate(rows, "stage_cost", args.threshold),
        "multishot": evaluate(rows, "fit_cost", args.threshold),
        "triangulation": evaluate(rows, "tri_cost", args.tri_threshold),
        "sweep": {
            "stage": [evaluate(rows, "stage_cost", t) for t in (0.05, 0.08, 0.1, 0.15, 0.2, 0.3)],
            "multishot": [evaluate(rows, "fit_cost", t) for t in (0.05, 0.08, 0.1, 0.15, 0.2, 0.3)],
            "triangulation": [evaluate(rows, "tri_cost", t) for t in (0.03, 0.05, 0.08, 0.1, 0.15, 0.2)],
        },
        "shot_changes": len(rows),
        "candidate_pairs": pairs,
        "seconds_per_pair": sum(r["seconds"] for r in rows) / max(pairs, 1),
    }
    mono = result.get("monocular", [])
    for label in ("floor", "none"):
        errs = [r["head_error_m"] for r in mono if r["support"] == label]
        if errs:
            out[f"monocular_{label}"] = {"person_views": len(errs), "median_head_error_m": float(np.median(errs)),
                                         "over_30cm": int(sum(e > 0.3 for e in errs))}
    return out


def print_table(result: dict) -> None:
    s = result["summary"]
    d = result["detection"]
    print(f"\nkeypoints: {d['frames']} images, {d['seconds_per_frame']:.3f} s/frame, boxes {d['detector_boxes']} detector + "
          f"{d['blazepose_boxes']} BlazePose; verified people per instant: {[g['people'] for g in result['ground_truth']]}")
    print(f"{s['shot_changes']} shot changes, {s['candidate_pairs']} candidate pairs, multi-shot {s['seconds_per_pair']:.3f} s/pair\n")
    print(f"{'re-ID (Hungarian)':<28}{'threshold':>10}{'precision':>11}{'recall':>8}{'F1':>7}{'TP/pred/true':>15}{'left out':>10}")
    for name in ("stage", "multishot", "triangulation"):
        for e in [s[name]] + s["sweep"][name]:
            label = f"{name} (default)" if e is s[name] else f"  {name}"
            print(f"{label:<28}{e['threshold']:>10.2f}{e['precision']:>11.3f}{e['recall']:>8.3f}{e['f1']:>7.3f}"
                  f"{e['true_positives']:>6}/{e['predicted']}/{e['actual']:<4}{e['unverified_matches_left_out']:>8}")
    for label in ("floor", "none"):
        m = s.get(f"monocular_{label}")
        if m:
            print(f"monocular head error, support {label:<6}: median {100 * m['median_head_error_m']:.1f} cm over "
                  f"{m['person_views']} person-views, {m['over_30cm']} over 30 cm")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threshold", type=float, default=HumansStageConfig().no_match_threshold)
    ap.add_argument("--tri-threshold", type=float, default=0.1)
    ap.add_argument("--gt-min-views", type=int, default=3)
    ap.add_argument("--gt-max-error", type=float, default=0.08)
    ap.add_argument("--monocular", action=argparse.BooleanOptionalAction, default=True,
                    help="also measure monocular head position error (with / without the derived floor)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--anny-cache", default=None)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if not DEMO.is_dir():
        sys.exit(f"panoptic_5view data not found at {DEMO}")
    t0 = time.perf_counter()
    result = run(args)
    result["summary"] = summarise(result, args)
    result["seconds_total"] = time.perf_counter() - t0
    result["args"] = vars(args)
    print_table(result)
    write_result(result, args.out, "humans_panoptic")


if __name__ == "__main__":
    main()
