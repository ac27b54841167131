"""Benchmark the 2D front end's recall on panoptic_5view (CMU Panoptic: 5 calibrated HD views x 5 instants,
people often cut by the frame edge or standing behind one another), against a labelling of who is where.

Labels (bench/labels/panoptic_5view_people.json, made once by `--make-labels`, annotations only): per
instant, every person whose detections agree across the calibrated views (bench/humans/panoptic.py
`consistent_people`: triangulated and reprojected into each view within 8 % of the person's size; tuples
of most views taken first, down to two views), with the 3D joints triangulated from those views. The
counts were checked by eye against the images (3 people at every instant); a person the labelling pass
sees in one view only is not labelled. The labelling pass runs the front end with permissive settings
(`LABEL_SETTINGS`, not the scored defaults), and the scored runs do not read it back.

Scoring, per image: a labelled person is *visible* where at least half of their triangulated joints
reproject into the image (occlusion by another person is not taken out). Detections are assigned to
visible people one-to-one (Hungarian) on the median distance between the detection's keypoints and
the person's reprojected joints, over the joints both have, divided by the person's reprojected size;
a pair under `--max-distance` (0.15) is a hit. Recall = hits / visible people. "Keypoints on their own
person": of the detections whose box overlaps a labelled person's reprojected box (IoU >= 0.3), the
share whose keypoints are nearest the person of their own box (and within `--max-distance`): a box on one
person carrying another's keypoints, or a face on someone else's body, fails. Detections on no labelled
person are counted as `unlabelled` (a person the labels miss or a false detection).

    python bench/humans/panoptic_detection.py --out bench/results/humans_panoptic_detection.json
    python bench/humans/panoptic_detection.py --make-labels   # rewrite the labels (needs the data)
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result  # noqa: E402
from bench.humans.panoptic import CAMERAS, DEMO, INSTANTS, consistent_people, load_cameras, undistorted  # noqa: E402
from services.humans import skeleton  # noqa: E402
from services.humans.cameras import Camera, triangulate_dlt  # noqa: E402
from services.humans.keypoints.config import KeypointsConfig  # noqa: E402
from services.humans.keypoints.sources import KeypointDetector  # noqa: E402
from shared.contracts.boxes import Box  # noqa: E402
from shared.contracts.keypoints import PersonKeypoints  # noqa: E402

LABELS = Path(__file__).resolve().parents[1] / "labels" / "panoptic_5view_people.json"
# The labelling pass: more candidate boxes than the defaults keep, so that people the scored front end
# misses in one view are still labelled from the other views.
LABEL_SETTINGS = {"candidate_score_threshold": 0.1, "candidate_min_score": 0.5}
# Tuples of more views are taken first; two views still label a person the others do not see (one
# standing at the edge of the dome is in two or three of the five images).
LABEL_MIN_VIEWS = 2
# Rows: the product's defaults (headline) and the front end without this work's additions (masked crops,
# crop retries, the ownership and left/right checks, candidate boxes, peel passes), for comparison.
# The front end's rows that every detection bench shares (bench/sitcom/detection.py too): its defaults first.
FRONT_END_ROWS: dict[str, dict] = {
    "defaults": {},
    "no person-mask check": {"min_mask_share": 0.0},
    "no blazepose tiles": {"blazepose_tiles": 0.0},
    "no border pass": {"blazepose": {"border_landmark_margins": []}},
    "YOLOv8 boxes (opt-in)": {"box_detector": "yolov8"},
    "YOLOv8 no whole-frame or peel": {"box_detector": "yolov8", "blazepose_boxes": False, "peel_passes": 0},
    "YOLOv8 + landmark model alone": {"box_detector": "yolov8", "blazepose": {"landmark_margins": [0.125, 0.5]}},
    "YOLOv8 + landmark alone no peel": {"box_detector": "yolov8", "blazepose_boxes": False, "peel_passes": 0,
                                        "blazepose": {"landmark_margins": [0.125, 0.5]}},
}
ROWS = {
    **FRONT_END_ROWS,
    "before (plain crops)": {"candidate_score_threshold": None, "peel_passes": 0, "min_mask_share": 0.0, "laterality": {"track": False, "facing": False},
                             "blazepose": {"mask_others": False, "crop_margins": [0.15], "regrow_outside_share": 1.0,
                                           "min_inside_share": 0.0}},
}


def detect_images(settings: dict, threads: int) -> tuple[dict[tuple[str, str], list], float]:
    conf = KeypointsConfig.model_validate({**settings, "detector": {"num_threads": threads}, "yolo": {"num_threads": threads}})
    out = {}
    with KeypointDetector(conf) as kd:
        for cam in CAMERAS:
            for inst in INSTANTS:
                kd.new_sequence()  # the five instants are minutes apart: no track between them
                bgr = cv2.imread(str(DEMO / cam / f"{cam}_{inst}.jpg"))
                out[(cam, inst)] = kd.detect(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), f"{cam}/{inst}")
        return out, kd.timing.per_frame_s


def make_labels(cams: dict, threads: int) -> dict:
    frames, _ = detect_images(LABEL_SETTINGS, threads)
    labels = {}
    for inst in INSTANTS:
        dets = [undistorted(frames[(c, inst)], *cams[c]) for c in CAMERAS]
        people = consistent_people([cams[c][0] for c in CAMERAS], dets, LABEL_MIN_VIEWS, 0.08)
        labels[inst] = []
        for tup in people:
            views = sorted(tup)
            P = np.stack([cams[CAMERAS[v]][0].P for v in views])
            X = triangulate_dlt(np.broadcast_to(P, (skeleton.NUM_JOINTS, *P.shape)),
                                np.stack([dets[v][tup[v]].xy() for v in views], 1),
                                np.stack([dets[v][tup[v]].conf() for v in views], 1))
            labels[inst].append({"views": [CAMERAS[v] for v in views],
                                 "joints_m": [None if not np.isfinite(x).all() else np.round(x, 4).tolist() for x in X]})
        print(f"{inst}: {len(labels[inst])} people, views {[len(p['views']) for p in labels[inst]]}", flush=True)
    return {"what": "people of panoptic_5view per instant: 3D joints (metres, the calibration's world) "
                    "triangulated from detections consistent in >= 3 views (bench/humans/panoptic_detection.py)",
            "label_settings": LABEL_SETTINGS, "joint_names": list(skeleton.JOINT_NAMES), "instants": labels}


def reprojected(person: dict, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Joints [23,2] of a labelled person in the view, and which of them exist and lie in the image."""
    X = np.array([j if j is not None else [np.nan] * 3 for j in person["joints_m"]], float)
    known = np.isfinite(X).all(-1)
    xy = np.full((skeleton.NUM_JOINTS, 2), np.nan)
    front = known.copy()
    front[known] = cam.to_camera(X[known])[:, 2] > 0
    xy[front] = cam.project(X[front])
    inside = front & (xy[:, 0] >= 0) & (xy[:, 0] < cam.width) & (xy[:, 1] >= 0) & (xy[:, 1] < cam.height)
    return xy, np.where(front, inside, False)


def distance(det: PersonKeypoints, xy: np.ndarray, known: np.ndarray) -> float:
    both = (det.conf() > 0) & known
    if both.sum() < 4:
        return np.inf
    size = float(np.ptp(xy[known], axis=0).max()) or 1.0
    return float(np.median(np.linalg.norm(det.xy()[both] - xy[both], axis=-1))) / size


def score_image(dets: list[PersonKeypoints], people: list[dict], cam: Camera, max_distance: float) -> dict:
    proj = [reprojected(p, cam) for p in people]
    known = [np.isfinite(xy).all(-1) for xy, _ in proj]
    visible = [k for k, ((_, inside), kn) in enumerate(zip(proj, known)) if kn.any() and inside.sum() >= 0.5 * kn.sum()]
    D = np.array([[distance(d, proj[k][0], known[k]) for k in range(len(people))] for d in dets]).reshape(len(dets), len(people))
    hits = 0
    if dets and visible:
        sub = np.where(np.isfinite(D[:, visible]), D[:, visible], 1e6)
        rows, cols = linear_sum_assignment(sub)
        hits = int(sum(sub[r, c] < max_distance for r, c in zip(rows, cols)))
    own = wrong = unlabelled = 0
    for i, d in enumerate(dets):
        boxes = []
        for k in range(len(people)):
            xy, inside = proj[k]
            pts = xy[inside] if inside.any() else np.zeros((0, 2))
            boxes.append(d.box.iou(Box(x0=pts[:, 0].min(), y0=pts[:, 1].min(), x1=pts[:, 0].max(), y1=pts[:, 1].max()))
                         if len(pts) >= 2 else 0.0)
        if not boxes or max(boxes) < 0.3:
            unlabelled += 1
            continue
        k_box = int(np.argmax(boxes))
        k_kp = int(np.argmin(D[i])) if np.isfinite(D[i]).any() else -1
        if k_kp == k_box and D[i, k_kp] < max_distance:
            own += 1
        else:
            wrong += 1
    return {"visible": len(visible), "hits": hits, "detections": len(dets), "own": own, "wrong": wrong, "unlabelled": unlabelled}


def run(args: argparse.Namespace) -> dict:
    cams = load_cameras(DEMO / "camera_parameters.json")
    labels = json.loads(LABELS.read_text())["instants"]
    result = {}
    for name in args.rows.split(","):
        settings = ROWS[name]
        frames, per_frame_s = detect_images(settings, args.threads)
        rows = []
        for (cam, inst), frame in frames.items():
            dets = undistorted(frame, *cams[cam])
            row = score_image(dets, labels[inst], cams[cam][0], args.max_distance)
            row.update(image=f"{cam}/{inst}", skipped=[s.reason for s in frame.skipped])
            rows.append(row)
        total = {k: sum(r[k] for r in rows) for k in ("visible", "hits", "detections", "own", "wrong", "unlabelled")}
        result[name] = {**total, "recall": total["hits"] / max(total["visible"], 1),
                        "own_share": total["own"] / max(total["own"] + total["wrong"], 1),
                        "seconds_per_frame": per_frame_s, "settings": settings, "rows": rows}
        print(json.dumps({k: v for k, v in result[name].items() if k != "rows"}), flush=True)
    return result


def print_table(result: dict) -> None:
    print(f"\n{'panoptic_5view, 25 images':<40}{'recall':>14}{'own keypoints':>16}{'unlabelled':>12}{'s/frame':>9}")
    for name, r in result.items():
        print(f"{name:<40}{r['hits']:>5}/{r['visible']:<3}{100 * r['recall']:>5.1f}%"
              f"{r['own']:>7}/{r['own'] + r['wrong']:<3}{100 * r['own_share']:>5.1f}%{r['unlabelled']:>12}{r['seconds_per_frame']:>9.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--make-labels", action="store_true", help="rewrite bench/labels/panoptic_5view_people.json")
    ap.add_argument("--max-distance", type=float, default=0.15)
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated, of: {', '.join(ROWS)}")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if not DEMO.is_dir():
        sys.exit(f"panoptic_5view data not found at {DEMO}")
    cv2.setNumThreads(args.threads)
    if args.make_labels:
        LABELS.parent.mkdir(parents=True, exist_ok=True)
        LABELS.write_text(json.dumps(make_labels(load_cameras(DEMO / "camera_parameters.json"), args.threads), indent=1))
        print(f"wrote {LABELS}")
        return
    result = run(args)
    result["args"] = vars(args)
    print_table({k: v for k, v in result.items() if k != "args"})
    write_result(result, args.out, "humans_panoptic_detection")


if __name__ == "__main__":
    main()
