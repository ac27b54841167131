"""The monocular fits of a finished demo, fit by fit: how far each is from the truth and why.

    python bench/sitcom/monocular.py DEMO_DIR [--rerun NAME --work DIR [--humans JSON] | --result STORE] [--out FILE]

DEMO_DIR is a `sitcoms3d demo` output (result/, truth/, demo_report.json). Without --rerun the demo's own
humans.json is scored (or that of --result, an earlier rerun's store of the same demo); with it the humans stage runs again on a hard-linked copy of the demo's store under
--work, with the demo's detected 2D and its options plus the --humans overrides (as the report's ablations do:
evaluation/episode/ablations.py), so the stage's code of this checkout is what is measured.

Prints the cross-shot score (evaluation/episode/cross_shot.py) and, per monocular fit matched to a true person,
the error of its pelvis distance from its camera (signed: negative = too near), the true action (standing,
walking, seated), whether it took its shape from a shot change, how many contact joints (ankles, feet) the
detection has against how many the truth sees, the fitted height against the truth, its feet-to-support gap and
its heading error (hips' left-right axis about the vertical); then the median depth error per group.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result  # noqa: E402
from evaluation.episode.ablations import HumansVariant, run_ablations  # noqa: E402
from evaluation.episode.cross_shot import score_cross_shot  # noqa: E402
from evaluation.episode.score import HIP_L, HIP_R, _expected, match_people, score_cameras  # noqa: E402
from services.humans.fit.init import CONTACT_JOINTS  # noqa: E402
from shared.contracts import artifacts as keys  # noqa: E402
from shared.contracts.cameras import CamerasFile  # noqa: E402
from shared.contracts.humans import HumansFile  # noqa: E402
from shared.contracts.synthetic_truth import SyntheticTruth  # noqa: E402
from shared.store.local import LocalStore  # noqa: E402


def _heading_deg(joints: np.ndarray) -> float:
    v = joints[HIP_L] - joints[HIP_R]
    return float(np.degrees(np.arctan2(v[1], v[0])))


def fit_rows(humans: HumansFile, estimated: CamerasFile, truth: SyntheticTruth) -> list[dict]:
    """One row per monocular fit matched to a true person (truth frame: z up, metres)."""
    _, sim = score_cameras(estimated, truth)
    if sim is None:
        raise SystemExit("too few registered cameras to align the result with the truth")
    heights = {a.actor_id: a.height_m for a in truth.actors}
    true_cams = truth.cameras.by_name()
    rows = []
    for fh in humans.frames:
        frame = truth.frame(fh.image_name)
        if frame is None or fh.image_name not in true_cams:
            continue
        people = _expected(frame)
        found = match_people([np.asarray(p.keypoints) for p in fh.people], people)
        centre = true_cams[fh.image_name].c2w()[:3, 3]
        for d, p in enumerate(fh.people):
            if p.method != "monocular" or d not in found:
                continue
            t = people[found[d]]
            j, g = sim.apply(np.asarray(p.joints_world)), np.asarray(t.joints_world)
            pel, pel_t = j[[HIP_L, HIP_R]].mean(0), g[[HIP_L, HIP_R]].mean(0)
            kp = np.asarray(p.keypoints)
            rows.append({
                "image": fh.image_name, "track": p.track_id, "actor": t.actor_id, "action": t.action,
                "depth_error_m": float(np.linalg.norm(pel - centre) - np.linalg.norm(pel_t - centre)),
                "pelvis_height_m": float(pel[2]), "true_pelvis_height_m": float(pel_t[2]),
                "height_m": p.height_m, "true_height_m": heights[t.actor_id], "shape_from": p.shape_from,
                "contact_joints_detected": int((kp[list(CONTACT_JOINTS), 2] > 0).sum()),
                "contact_joints_visible": int(np.asarray(t.joint_visible)[list(CONTACT_JOINTS)].sum()),
                "support_gap_m": p.support_gap_m, "flipped": p.flipped,
                "heading_error_deg": float((_heading_deg(j) - _heading_deg(g) + 180) % 360 - 180),
                "mpjpe_mm": float(1000 * np.linalg.norm(j - g, axis=1).mean()),
            })
    return rows


def groups(rows: list[dict]) -> dict[str, dict[str, dict]]:
    """Median |depth error| (cm) and count per action, per shape source, per feet detected or not."""
    keyed = {"action": lambda r: r["action"], "shape_from": lambda r: r["shape_from"],
             "feet_detected": lambda r: str(r["contact_joints_detected"] > 0)}
    out = {}
    for name, key in keyed.items():
        by = defaultdict(list)
        for r in rows:
            by[key(r)].append(abs(r["depth_error_m"]))
        out[name] = {k: {"fits": len(v), "median_abs_depth_error_cm": round(100 * float(np.median(v)), 1)}
                     for k, v in sorted(by.items())}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo", type=Path)
    ap.add_argument("--rerun", default=None, help="name of a humans-stage rerun on a linked copy (needs --work)")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--humans", default="{}", help="JSON overrides of the humans stage's options for the rerun")
    ap.add_argument("--result", type=Path, default=None, help="score this store (a rerun of the same demo) instead")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    truth = SyntheticTruth.model_validate_json((args.demo / "truth" / "truth.json").read_text())
    result = args.result or args.demo / "result"
    if args.rerun:
        if args.work is None:
            raise SystemExit("--rerun needs --work")
        base = json.loads((args.demo / "demo_report.json").read_text())["options"]
        variant = HumansVariant(name=args.rerun, humans=json.loads(args.humans), rows={"monocular": args.rerun})
        report = run_ablations(args.demo, args.work, truth, base, [variant])
        if report.variants[0].failed:
            raise SystemExit(report.variants[0].failed)
        result = args.work / args.rerun / "result"
    store = LocalStore(result)
    estimated = store.get_model(keys.CAMERAS, CamerasFile)
    humans = store.get_model(keys.HUMANS, HumansFile)
    _, sim = score_cameras(estimated, truth)
    cross = score_cross_shot(humans, estimated, truth, sim, "monocular")
    rows = fit_rows(humans, estimated, truth)
    print(f"{'image':<24}{'track':>6}{'actor':>6} {'action':<9}{'depth err':>10}{'height':>13}{'shape':>12}"
          f"{'feet det/vis':>13}{'gap':>7}{'heading':>8}")
    for r in rows:
        gap = "" if r["support_gap_m"] is None else f"{r['support_gap_m']:+.2f}"
        print(f"{r['image']:<24}{r['track']:>6}{r['actor']:>6} {r['action']:<9}{r['depth_error_m']:>+10.2f}"
              f"{r['height_m']:>7.2f}/{r['true_height_m']:.2f}{r['shape_from']:>12}"
              f"{r['contact_joints_detected']:>7}/{r['contact_joints_visible']:<5}{gap:>7}{r['heading_error_deg']:>+8.0f}")
    g = groups(rows)
    for name, by in g.items():
        print(f"{name}: " + ", ".join(f"{k} {v['median_abs_depth_error_cm']} cm ({v['fits']})" for k, v in by.items()))
    turned = sum(abs(r["heading_error_deg"]) > 45 for r in rows)
    print(f"cross-shot PCK@0.5 {cross.pck_at_0_5}, pelvis distance error {cross.pelvis_distance_error_cm} cm, "
          f"MPJPE {cross.mpjpe_mm} mm; {turned} of {len(rows)} fits turned over 45 deg")
    write_result({"demo": str(args.demo), "rerun": args.rerun, "humans": json.loads(args.humans),
                  "cross_shot": cross.model_dump(), "groups": g, "turned_over_45_deg": turned, "fits": rows},
                 args.out, "sitcom_monocular")


if __name__ == "__main__":
    main()
