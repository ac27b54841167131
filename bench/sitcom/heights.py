"""Where the heights of a finished demo's people go wrong: the calibrated multi-shot fit of every true person seen on
both sides of a shot change, from the true 2D (the truth's pixels of its visible joints) or the demo's detected 2D,
in the true (metric) cameras or the demo's SfM cameras scaled by the measured or the true world scale.

    python -m bench.sitcom.heights DEMO [--rows 0,1] [--humans JSON] [--out FILE]

DEMO is a finished `sitcoms3d demo` output (result/ with humans/, truth/). Each row fits the shot change's pair of one
actor on its own (no other candidate, so no re-ID error; the stage's multi-shot options, preset included, from demo_report.json; no
E_structure: the density grid lives in the SfM world) and reports the fitted height against the actor's: the median
|error| over the fits and over the actors (each actor's median fit, as people.json takes a track's median), the
scale-free relative error, the signed median, the 2D PCK@0.05 of the detections used, and the pair's two bodies
against the actor's true joints (MPJPE and legs: knees, ankles, feet; in the truth world, the SfM rows through the
camera alignment; the mean over the fits and their median, one diverged fit being enough to swamp the mean). The world scale's own
error (the measured metres per unit against the camera alignment's) is printed first: it scales every height of the
`estimated scale` rows alike. Rows:

* true 2D, true cameras: the body fit alone (shape and pose from perfect 2D);
* detected 2D, true cameras: + the detector's 2D;
* detected 2D, SfM cameras, true scale: + the SfM cameras' error;
* detected 2D, SfM cameras, measured scale: the product's path (+ the world scale);
* true 2D, SfM cameras, measured scale: the world scale with perfect 2D;
* detected 2D at the visible joints, true cameras: the detector's pixels and confidences where the truth sees the
  joint, none elsewhere (what its guesses of hidden joints cost);
* true 2D at the detected joints, true cameras: the true pixels with the detector's confidences where it reports the
  joint (what its pixel errors cost, its choice and weighting of joints kept).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from bench.sitcom.multishot import LEGS
from evaluation.episode.score import _expected, score_cameras, truth_matches
from services.humans import inputs
from services.humans.cameras import Camera
from services.humans.config import HUMANS_PRESETS, HumansStageConfig
from services.humans.fit.multishot import PairFit, fit_shot_change
from services.humans.stage import build_body_model
from services.humans.world_scale import metric_cameras
from shared.contracts import artifacts as keys
from shared.contracts.boxes import Box
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import PeopleFile
from shared.contracts.keypoints import KeypointsFile, PersonKeypoints
from shared.contracts.synthetic_truth import SyntheticTruth, TruthPerson
from shared.geometry.similarity import Similarity
from shared.stage_contract import deep_merge
from shared.store.local import LocalStore

ROWS = (("true 2D, true cameras", "true", "true"),
        ("detected 2D, true cameras", "detected", "true"),
        ("detected 2D, SfM cameras, true scale", "detected", "sfm_true_scale"),
        ("detected 2D, SfM cameras, measured scale", "detected", "sfm_measured_scale"),
        ("true 2D, SfM cameras, measured scale", "true", "sfm_measured_scale"),
        ("detected 2D at the visible joints, true cameras", "detected_visible", "true"),
        ("true 2D at the detected joints, true cameras", "true_detected", "true"))


def true_keypoints(person: TruthPerson) -> PersonKeypoints:
    """The perfect detection: the true pixels of the visible joints, confidence 1 (0 elsewhere)."""
    xy, seen = np.asarray(person.joints_px, float), np.asarray(person.joint_visible, bool)
    lo, hi = xy[seen].min(0), xy[seen].max(0)
    return PersonKeypoints(joints=np.where(seen[:, None], xy, 0.0).tolist(), confidence=seen.astype(float).tolist(),
                           box=Box(x0=lo[0], y0=lo[1], x1=hi[0], y1=hi[1]), score=1.0)


def mixed_keypoints(det: PersonKeypoints, person: TruthPerson, source: str) -> PersonKeypoints:
    """`detected_visible`: the detection without the joints the truth does not see; `true_detected`: the true pixels
    with the detection's confidences (its joints)."""
    xy, c = np.asarray(det.joints, float), np.asarray(det.confidence, float)
    if source == "detected_visible":
        c = np.where(np.asarray(person.joint_visible, bool), c, 0.0)
    else:
        xy = np.where((c > 0)[:, None], np.asarray(person.joints_px, float), 0.0)
    return det.model_copy(update={"joints": xy.tolist(), "confidence": c.tolist()})


def pck(det: PersonKeypoints, person: TruthPerson, threshold: float = 0.05) -> tuple[int, int]:
    """(joints within threshold x the true box diagonal, joints both seen and detected)."""
    seen = np.asarray(person.joint_visible, bool) & (np.asarray(det.confidence) > 0)
    err = np.linalg.norm(np.asarray(det.joints)[seen] - np.asarray(person.joints_px)[seen], axis=1)
    box = person.amodal_box or person.box
    return int((err < threshold * box.diagonal).sum()), int(seen.sum())


def joint_errors(pair: PairFit, people: tuple[TruthPerson, TruthPerson], to_truth: tuple[Similarity, float] | None
                 ) -> np.ndarray:
    """[2,23] the pair's two bodies' joint errors (metres) against the true people; `to_truth`: (the camera
    alignment, the metres per unit the fit's cameras were scaled by) for a fit in the SfM cameras, None for the true."""
    out = []
    for joints, person in zip((pair.joints_a, pair.joints_b), people):
        j = joints if to_truth is None else to_truth[0].apply(joints / to_truth[1])
        out.append(np.linalg.norm(j - np.asarray(person.joints_world), axis=1))
    return np.stack(out)


def summary(rows: list[dict]) -> dict:
    if not rows:
        return {"fits": 0}
    err = np.array([r["height_m"] - r["true_height_m"] for r in rows])
    by_actor: dict[int, list[dict]] = {}
    for r in rows:
        by_actor.setdefault(r["actor"], []).append(r)
    actor_err = {a: float(np.median([x["height_m"] for x in v]) - v[0]["true_height_m"]) for a, v in by_actor.items()}
    est, ref = np.array([r["height_m"] for r in rows]), np.array([r["true_height_m"] for r in rows])
    rel = np.abs((est / np.median(est)) / (ref / np.median(ref)) - 1)
    return {"fits": len(rows), "median_abs_cm": float(100 * np.median(np.abs(err))),
            "median_signed_cm": float(100 * np.median(err)),
            "actors_median_abs_cm": float(100 * np.median(np.abs(list(actor_err.values())))),
            "actor_error_cm": {str(a): round(100 * e, 1) for a, e in sorted(actor_err.items())},
            "relative_pct": float(100 * np.median(rel)),
            "mpjpe_mm": float(np.mean([r["mpjpe_mm"] for r in rows])),
            "mpjpe_median_mm": float(np.median([r["mpjpe_mm"] for r in rows])),
            "legs_mm": float(np.mean([r["legs_mm"] for r in rows]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo", type=Path)
    ap.add_argument("--result", type=Path, default=None, help="a rerun's store of the same demo (default DEMO/result)")
    ap.add_argument("--rows", default=",".join(str(k) for k in range(len(ROWS))),
                    help="comma-separated row numbers (0-based, in the order above): each fit is slow on a busy machine")
    ap.add_argument("--humans", default="{}", help="JSON overrides of the humans stage's options (merged over the demo's)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    truth = SyntheticTruth.model_validate_json((args.demo / "truth" / "truth.json").read_text())
    store = LocalStore(args.result or args.demo / "result")
    options = json.loads((args.demo / "demo_report.json").read_text()).get("options", {})
    conf = HumansStageConfig.model_validate(deep_merge(deep_merge(HUMANS_PRESETS[options.get("preset", "default")],
                                                                  options.get("humans", {})), json.loads(args.humans)))
    model = build_body_model(conf)
    estimated = store.get_model(keys.CAMERAS, CamerasFile)
    _, sim = score_cameras(estimated, truth)
    assert sim is not None
    scale = store.get_model(keys.HUMANS_PEOPLE, PeopleFile).world_scale
    measured = 1.0 if scale is None else scale.metres_per_unit
    print(f"world scale: measured {measured:.4f} m/unit, true {sim.scale:.4f} (camera alignment): "
          f"{100 * (measured / sim.scale - 1):+.1f} % (every measured-scale height by as much)", flush=True)
    keypoints = {f.image: f.people for f in store.get_model(keys.HUMANS_KEYPOINTS, KeypointsFile).frames}
    true_frames = {f.image_name: f for f in truth.cameras.frames}
    sfm = {f.image_name: f for f in estimated.frames}
    heights = {a.actor_id: a.height_m for a in truth.actors}

    def camera(name: str, kind: str) -> Camera | None:
        if kind == "true":
            return Camera.from_frame(true_frames[name])
        f = sfm.get(name)
        if f is None or not f.registered:
            return None
        return metric_cameras([Camera.from_frame(f)], scale_of(kind))[0]

    def scale_of(kind: str) -> float:
        return measured if kind == "sfm_measured_scale" else sim.scale

    rows = [ROWS[int(k)] for k in args.rows.split(",") if k]
    results: dict[str, list[dict]] = {label: [] for label, _, _ in rows}
    hits = [0, 0]
    for change in truth.shot_changes:
        fa, fb = truth.frame(change.frame_a), truth.frame(change.frame_b)
        pa, pb = _expected(fa), _expected(fb)
        found = {}
        for name in (fa.image_name, fb.image_name):
            dets = keypoints.get(name, [])
            m = truth_matches(truth, name, [np.c_[np.asarray(d.joints), np.asarray(d.confidence)] for d in dets])
            found[name] = {person.actor_id: dets[d] for d, person in m.items()}
        for a in pa:
            b = next((p for p in pb if p.actor_id == a.actor_id), None)
            if b is None:
                continue
            detected = (found[fa.image_name].get(a.actor_id), found[fb.image_name].get(a.actor_id))
            for det, person in zip(detected, (a, b)):
                if det is not None:
                    got = pck(det, person)
                    hits[0] += got[0]
                    hits[1] += got[1]
            for label, source, kind in rows:
                ka, kb = (true_keypoints(a), true_keypoints(b)) if source == "true" else detected
                if source in ("detected_visible", "true_detected") and ka is not None and kb is not None:
                    ka, kb = mixed_keypoints(ka, a, source), mixed_keypoints(kb, b, source)
                ca, cb = camera(fa.image_name, kind), camera(fb.image_name, kind)
                if ka is None or kb is None or ca is None or cb is None:
                    continue
                lens = true_frames if kind == "true" else sfm  # the pixels as that camera's pinhole sees them
                ka, kb = inputs.pinhole_people([ka], lens[fa.image_name])[0], inputs.pinhole_people([kb], lens[fb.image_name])[0]
                pair = fit_shot_change(model, ca, [ka], cb, [kb], conf.multishot).pair(0, 0)
                if pair is None or not np.isfinite(pair.cost):
                    continue
                err = joint_errors(pair, (a, b), None if kind == "true" else (sim, scale_of(kind)))
                results[label].append({"change": f"{change.frame_a} -> {change.frame_b}", "actor": a.actor_id,
                                       "action": a.action, "height_m": pair.height_m,
                                       "true_height_m": heights[a.actor_id], "seated": pair.seated,
                                       "mpjpe_mm": float(1000 * err.mean()), "legs_mm": float(1000 * err[:, LEGS].mean())})
                print(f"  {label:<44} actor {a.actor_id} {a.action:<9} {pair.height_m:.3f} (true "
                      f"{heights[a.actor_id]:.3f}) {change.frame_a} -> {change.frame_b}", flush=True)
    print(f"detected 2D used: PCK@0.05 {100 * hits[0] / max(hits[1], 1):.1f} % of {hits[1]} joints")
    print(f"\n{'row':<44}{'fits':>5}{'|err| cm':>9}{'signed':>8}{'actors':>8}{'rel %':>7}{'MPJPE':>7}{'median':>7}{'legs':>6}"
          "  per actor (cm)")
    table = {}
    for label, _, _ in rows:
        s = summary(results[label])
        table[label] = {**s, "fits_detail": results[label]}
        if not s["fits"]:
            print(f"{label:<44}{0:>5}")
            continue
        print(f"{label:<44}{s['fits']:>5}{s['median_abs_cm']:>9.1f}{s['median_signed_cm']:>8.1f}"
              f"{s['actors_median_abs_cm']:>8.1f}{s['relative_pct']:>7.1f}{s['mpjpe_mm']:>7.0f}{s['mpjpe_median_mm']:>7.0f}{s['legs_mm']:>6.0f}"
              f"  {s['actor_error_cm']}")
    print(f"\nper fit, height (s: seated start kept) and MPJPE mm ({' | '.join(label for label, _, _ in rows)}):")
    keyed = [{(r["change"], r["actor"]): r for r in results[label]} for label, _, _ in rows]
    for key in sorted(set().union(*keyed), key=lambda k: (k[1], k[0])):
        cells = [f"{k[key]['height_m']:.3f}{'s' if k[key]['seated'] else ' '}{k[key]['mpjpe_mm']:>4.0f}" if key in k
                 else "  -       " for k in keyed]
        r = next(k[key] for k in keyed if key in k)
        print(f"  actor {key[1]} {r['action']:<9} true {r['true_height_m']:.3f}  " + "  ".join(cells) + f"  {key[0]}")
    write_result({"demo": str(args.demo), "world_scale": {"measured": measured, "true": sim.scale},
                  "pck_0.05": hits[0] / max(hits[1], 1), "rows": table}, args.out, "sitcom_heights")


if __name__ == "__main__":
    main()
