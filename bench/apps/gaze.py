"""Gaze on a finished demo (issue 14), scored as the demo scores it (evaluation/episode/applications.py), with the
error split the way it is diagnosed: face visible or not, the true gaze towards or away from the camera, the fit
multi-shot or monocular, the gaze's source; and the 3D error split into the fitted body's facing (its root
orientation's forward, in the frame's camera) and the head's own turn from the body (the gaze in the root's frame).

    python -m bench.apps.gaze --demo out/demo                  # score the demo's own analytics
    python -m bench.apps.gaze --demo out/demo --rerun          # rerun the analytics stage on a linked copy first
    python -m bench.apps.gaze --demo out/demo --result W/ours/result --rerun   # ... of a humans-stage rerun

`--rerun` runs this checkout's analytics stage, with the options the demo ran with (its demo_report.json), over a
hard-linked copy of the demo's store (`--work`, default a folder beside the JSON), so the demo is left as it was.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from bench.common import write_result
from evaluation.episode.applications import (
    gaze_matches,
    score_applications,
    track_actors,
)
from evaluation.episode.score import align_cameras
from services.analytics.config import GazeConfig
from services.analytics.gaze.head_pose import FRONT_OF_FACE, HEAD_FORWARD
from services.analytics.inputs import frame_camera
from services.humans.cameras import Camera
from shared.contracts.analytics import GazeFile
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.store.local import linked_copy

PCGD_DEG = 20.0


def rerun_analytics(demo: Path, work: Path, analytics: dict | None = None, source: Path | None = None) -> float:
    """The analytics stage over a linked copy of `source` (default `demo`/result) at `work`, with the demo's options
    and `analytics` over its analytics settings; its wall time."""
    from services.pipeline.embedded import run_embedded

    options: dict = {}
    report = demo / "demo_report.json"
    if report.exists():
        options = json.loads(report.read_text()).get("options") or {}
    if analytics:
        options = {**options, "analytics": {**options.get("analytics", {}), **analytics}}
    linked_copy(source or demo / "result", work, leave_out=("analytics",))
    t0 = time.perf_counter()
    run_embedded(demo / "episode", work, ["analytics"], options=options, progress=False)
    return time.perf_counter() - t0


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12), -1, 1))))


def person_rows(result: Path, truth: SyntheticTruth) -> list[dict]:
    """One row per matched person-frame: GazeMatch's figures plus the body-facing and head-turn errors."""
    humans = HumansFile.model_validate_json((result / "humans" / "humans.json").read_text())
    gaze = GazeFile.model_validate_json((result / "analytics" / "gaze.json").read_text())
    cameras = CamerasFile.model_validate_json((result / "cameras.json").read_text())
    sim, _ = align_cameras(cameras, truth.cameras)
    estimated, true_cams = cameras.by_name(), truth.cameras.by_name()
    track_actor = track_actors(humans, truth, sim)
    matches = gaze_matches(gaze, humans, estimated, truth, track_actor)
    rows = []
    for m, person in matches:
        fh = humans.frames[m.frame]
        fit, pg = fh.people[m.person], gaze.frames[m.frame].people[m.person]
        est_cam, true_cam = frame_camera(estimated[fh.image_name], fh), Camera.from_frame(true_cams[fh.image_name])
        root = Rotation.from_rotvec(fit.params.orient).as_matrix()
        true_root = Rotation.from_rotvec(person.body.orient).as_matrix()
        body, true_body = est_cam.R @ root @ HEAD_FORWARD, true_cam.R @ true_root @ HEAD_FORWARD
        turn = root.T @ est_cam.R.T @ np.asarray(pg.direction_camera)
        true_turn = true_root.T @ np.asarray(person.gaze)
        rows.append({**{k: v for k, v in vars(m).items() if k != "truth_direction_camera"},
                     "shot": fh.shot, "face_detected": _face_detected(fit.keypoints), "face_score": fit.face_score,
                     "truth_target": person.gaze_target.kind, "target": pg.target.kind,
                     "target_track": pg.target.track_id, "target_offscreen": pg.target.seen_in is not None,
                     "target_track_actor": None if pg.target.track_id is None else track_actor.get(pg.target.track_id),
                     "body_error_deg": _angle(body, true_body),
                     "head_turn_error_deg": _angle(turn, true_turn),
                     "truth_head_turn_deg": _angle(true_turn, HEAD_FORWARD),
                     "truth_body_towards_camera": bool(true_body[2] < 0), "body_towards_camera": bool(body[2] < 0)})
    return rows


def _face_detected(keypoints: list[list[float]]) -> bool:
    """The keypoint detector's front of the face (nose and both eyes) at the gaze's face_min_confidence."""
    return all(keypoints[j][2] >= GazeConfig().face_min_confidence for j in FRONT_OF_FACE)


def breakdown(rows: list[dict]) -> list[dict]:
    """The rows' figures per group (a group with no rows is left out)."""
    face_found = GazeConfig().face_detector_score
    groups = {
        "all": lambda r: True,
        "visible face (truth)": lambda r: r["visible_face"],
        "no visible face": lambda r: not r["visible_face"],
        "true gaze towards camera": lambda r: r["truth_towards_camera"],
        "true gaze away from camera": lambda r: not r["truth_towards_camera"],
        "front of face detected": lambda r: r["face_detected"],
        "front of face not detected": lambda r: not r["face_detected"],
        "face found (face_score)": lambda r: r["face_score"] is not None and r["face_score"] >= face_found,
        "no face found (face_score)": lambda r: r["face_score"] is not None and r["face_score"] < face_found,
        "not looked at (no face_score)": lambda r: r["face_score"] is None,
        "multishot fit": lambda r: r["method"] == "multishot",
        "monocular fit": lambda r: r["method"] == "monocular",
        "true away, face found": lambda r: not r["truth_towards_camera"] and r["face_score"] is not None
        and r["face_score"] >= face_found,
        "true away, no face found": lambda r: not r["truth_towards_camera"] and r["face_score"] is not None
        and r["face_score"] < face_found,
        "towards/away wrong": lambda r: r["towards_camera"] != r["truth_towards_camera"],
        "body facing wrong (>90 deg)": lambda r: r["body_error_deg"] > 90,
    }
    out, total = [], sum(r["angle_deg"] for r in rows)
    for name, keep in groups.items():
        g = [r for r in rows if keep(r)]
        if not g:
            continue
        hits = [r["hit"] for r in g if r["hit"] is not None]
        out.append({"group": name, "n": len(g),
                    "pcgd_at_20": float(np.mean([r["image_angle_deg"] <= PCGD_DEG for r in g])),
                    "mean_angle_deg": float(np.mean([r["angle_deg"] for r in g])),
                    "error_share": float(sum(r["angle_deg"] for r in g) / max(total, 1e-12)),
                    "median_angle_deg": float(np.median([r["angle_deg"] for r in g])),
                    "body_error_deg": float(np.median([r["body_error_deg"] for r in g])),
                    "head_turn_error_deg": float(np.median([r["head_turn_error_deg"] for r in g])),
                    "targets": len(hits), "target_top1": float(np.mean(hits)) if hits else None})
    return out


def target_outcome(row: dict) -> str:
    """What became of a true target: right, or which way the pick went wrong (a person looked at but another
    person picked, on screen or off it, or a track no actor matched: a false or badly placed track)."""
    if row["hit"]:
        return "right"
    if row["target"] != "person":
        return f"picked {row['target']}"
    where = "off screen" if row["target_offscreen"] else "on screen"
    if row["target_track_actor"] is None:
        return f"picked a track of no actor ({where})"
    return f"picked another person ({where})" if row["truth_target"] == "person" else f"picked a person ({where})"


def target_table(rows: list[dict]) -> list[dict]:
    """Per face visible or not and true target kind (person or object), the count of each outcome."""
    counts: Counter = Counter((r["visible_face"], r["truth_target"], target_outcome(r)) for r in rows
                              if r["hit"] is not None)
    return [{"visible_face": v, "truth_target": t, "outcome": o, "n": n} for (v, t, o), n in sorted(counts.items())]


def print_tables(score, groups: list[dict], targets: list[dict]) -> None:
    print(f"{'gaze':<22} {'PCGD@20':>9} {'mean err':>9} {'looks-at top-1':>16}")
    for label, g in (("all people", score.gaze_all), ("visible face", score.gaze_visible_face)):
        top1 = "-" if g.target_top1 is None else f"{100 * g.target_top1:.1f} % ({g.targets})"
        print(f"{label + f' ({g.people})':<22} {100 * (g.pcgd_at_20 or 0):>8.1f}% {g.mean_angular_error_deg or 0:>8.1f}°"
              f" {top1:>16}")
    cut = "-" if score.cut_top1 is None else f"{100 * score.cut_top1:.1f} %"
    print(f"across cuts: lands on the true target {cut} ({score.cut_rays} rays)\n")
    print(f"{'group':<30} {'n':>4} {'PCGD':>7} {'mean':>7} {'median':>7} {'share':>6} {'body':>7} {'turn':>7} "
          f"{'top-1':>12}")
    for g in groups:
        top1 = "-" if g["target_top1"] is None else f"{100 * g['target_top1']:.0f} % ({g['targets']})"
        print(f"{g['group']:<30} {g['n']:>4} {100 * g['pcgd_at_20']:>6.1f}% {g['mean_angle_deg']:>6.1f}° "
              f"{g['median_angle_deg']:>6.1f}° {100 * g['error_share']:>5.0f}% {g['body_error_deg']:>6.1f}° "
              f"{g['head_turn_error_deg']:>6.1f}° "
              f"{top1:>12}")
    print("(share: of the summed 3D error of all people; body: median error of the fitted root's facing; turn: median "
          "error of the head's turn from the body)")
    print(f"\n{'targets: face':<14} {'truth':<7} {'outcome':<42} {'n':>4}")
    for t in targets:
        print(f"{'visible' if t['visible_face'] else 'not visible':<14} {t['truth_target']:<7} {t['outcome']:<42} "
              f"{t['n']:>4}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, default=Path("out/demo"))
    ap.add_argument("--result", type=Path, default=None,
                    help="score (or with --rerun, copy) this store instead of the demo's result: a humans-stage "
                         "rerun of the same demo (bench/sitcom/monocular.py --rerun)")
    ap.add_argument("--rerun", action="store_true", help="rerun the analytics stage on a linked copy first")
    ap.add_argument("--work", type=Path, default=None, help="where the linked copy goes (with --rerun)")
    ap.add_argument("--analytics", type=json.loads, default=None,
                    help='JSON over the analytics settings with --rerun, e.g. \'{"gaze": {"face_detector": false}}\'')
    ap.add_argument("--out", default=None, help="JSON path (default bench/results/gaze.json)")
    ap.add_argument("--rows", action="store_true", help="also write every person-frame row into the JSON")
    args = ap.parse_args()
    truth = SyntheticTruth.model_validate_json((args.demo / "truth" / "truth.json").read_text())
    result, seconds = args.result or args.demo / "result", None
    if args.rerun:
        result = args.work or Path(tempfile.mkdtemp(prefix="gaze-bench-"))
        seconds = rerun_analytics(args.demo, result, args.analytics, args.result)
    sim, _ = align_cameras(CamerasFile.model_validate_json((result / "cameras.json").read_text()), truth.cameras)
    score = score_applications(result, truth, sim)
    if score is None:
        raise SystemExit(f"{result} has no analytics: run the analytics stage (or pass --rerun)")
    rows = person_rows(result, truth)
    groups, targets = breakdown(rows), target_table(rows)
    print_tables(score, groups, targets)
    doc = {"demo": str(args.demo), "result": str(result), "analytics_s": seconds, "analytics": args.analytics,
           "score": score.model_dump(mode="json"), "groups": groups, "targets": targets}
    if args.rows:
        doc["rows"] = rows
    write_result(doc, args.out, "gaze")


if __name__ == "__main__":
    main()
