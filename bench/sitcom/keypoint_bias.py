"""Where a finished demo's detected 2D joints sit against the truth's, per joint and per action (standing, walking,
seated): the median offset in the person's 2D torso frame (along the hip-to-shoulder axis, positive = towards the
shoulders, and across it) in units of the true 2D torso length, the median offset's size, the median confidence,
and how often a joint the truth hides is reported anyway (and at what confidence).

    python -m bench.sitcom.keypoint_bias DEMO [--result DIR] [--out FILE]

A steady offset over every action is a definitional one (the detector's joint is not the body model's); one that
only a pose shows (seated hips) is not. Detections are matched to true people as the demo's scoring does
(evaluation/episode/score.py `truth_matches`); person-frames whose true 2D torso is under 5 px are left out.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from evaluation.episode.score import truth_matches
from services.humans import skeleton
from shared.contracts import artifacts as keys
from shared.contracts.keypoints import KeypointsFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.store.local import LocalStore


def torso_offsets(detected: np.ndarray, true: np.ndarray) -> np.ndarray | None:
    """[23,2] offsets of detected [23,2] from true [23,2] pixels along and across the true hip-to-shoulder axis, in
    true torso lengths; None when the true torso is under 5 px."""
    axis = true[list(skeleton.SHOULDERS)].mean(0) - true[list(skeleton.HIPS)].mean(0)
    length = float(np.linalg.norm(axis))
    if length < 5.0:
        return None
    up = axis / length
    across = np.array([-up[1], up[0]])
    err = detected - true
    return np.c_[err @ up, err @ across] / length


def collect(truth: SyntheticTruth, keypoints: KeypointsFile) -> dict[str, dict[str, np.ndarray]]:
    """Per action: offsets [n,23,2], true visibility [n,23], confidence [n,23] of the matched detections."""
    found = {f.image: f.people for f in keypoints.frames}
    rows: dict[str, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {}
    for frame in truth.frames:
        dets = found.get(frame.image_name, [])
        matched = truth_matches(truth, frame.image_name,
                                [np.c_[np.asarray(d.joints), np.asarray(d.confidence)] for d in dets])
        for d, person in matched.items():
            off = torso_offsets(np.asarray(dets[d].joints, float), np.asarray(person.joints_px, float))
            if off is not None:
                rows.setdefault(person.action, []).append(
                    (off, np.asarray(person.joint_visible, bool), np.asarray(dets[d].confidence, float)))
    return {a: {"offset": np.array([r[0] for r in v]), "visible": np.array([r[1] for r in v]),
                "confidence": np.array([r[2] for r in v])} for a, v in rows.items()}


def joint_rows(data: dict[str, np.ndarray]) -> list[dict]:
    off, vis, conf = data["offset"], data["visible"], data["confidence"]
    out = []
    for k, name in enumerate(skeleton.JOINT_NAMES):
        seen, hidden = vis[:, k] & (conf[:, k] > 0), ~vis[:, k]
        guessed = hidden & (conf[:, k] > 0)
        row = {"joint": name, "seen": int(seen.sum()), "hidden": int(hidden.sum()),
               "reported_when_hidden": float(guessed.sum() / max(hidden.sum(), 1)),
               "confidence_when_hidden": float(np.median(conf[guessed, k])) if guessed.any() else None}
        if seen.any():
            row.update(along=float(np.median(off[seen, k, 0])), across=float(np.median(off[seen, k, 1])),
                       size=float(np.median(np.linalg.norm(off[seen, k], axis=-1))),
                       confidence=float(np.median(conf[seen, k])))
        out.append(row)
    return out


def _f(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo", type=Path)
    ap.add_argument("--result", type=Path, default=None, help="a rerun's store of the same demo (default DEMO/result)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    truth = SyntheticTruth.model_validate_json((args.demo / "truth" / "truth.json").read_text())
    keypoints = LocalStore(args.result or args.demo / "result").get_model(keys.HUMANS_KEYPOINTS, KeypointsFile)
    table = {}
    for action, data in sorted(collect(truth, keypoints).items()):
        table[action] = joint_rows(data)
        print(f"\n{action}: {len(data['offset'])} person-frames (offsets in true torso lengths; along + = towards "
              f"the shoulders)")
        print(f"  {'joint':<16}{'seen':>5}{'along':>8}{'across':>8}{'size':>7}{'conf':>6}{'hidden':>8}{'reported':>9}"
              f"{'conf':>6}")
        for r in table[action]:
            print(f"  {r['joint']:<16}{r['seen']:>5}{_f(r.get('along'), '+.3f'):>8}{_f(r.get('across'), '+.3f'):>8}"
                  f"{_f(r.get('size'), '.3f'):>7}{_f(r.get('confidence'), '.2f'):>6}{r['hidden']:>8}"
                  f"{r['reported_when_hidden']:>9.2f}{_f(r['confidence_when_hidden'], '.2f'):>6}")
    write_result({"demo": str(args.demo), "actions": table}, args.out, "sitcom_keypoint_bias")


if __name__ == "__main__":
    main()
