"""The monocular fits of a finished demo, fit by fit: how far each is from the truth and why.

    python bench/sitcom/monocular.py DEMO_DIR [--rerun NAME --work DIR [--humans JSON] | --result STORE] [--out FILE]
    python bench/sitcom/monocular.py DEMO_DIR --ablations --work DIR [--out FILE]

DEMO_DIR is a `sitcoms3d demo` output (result/, truth/, demo_report.json). Without --rerun the demo's own
humans.json is scored (or that of --result, an earlier rerun's store of the same demo); with it the humans stage runs again on a hard-linked copy of the demo's store under
--work, with the demo's detected 2D and its options plus the --humans overrides (as the report's ablations do:
evaluation/episode/ablations.py), so the stage's code of this checkout is what is measured.

Prints the cross-shot score (evaluation/episode/cross_shot.py) and, per monocular fit matched to a true person,
the error of its pelvis distance from its camera (signed: negative = too near), the true action (standing,
walking, seated), whether it took its shape from a shot change, how many contact joints (ankles, feet) the
detection has against how many the truth sees, the fitted height against the truth, its feet-to-support gap and
its heading error (hips' left-right axis about the vertical), the true person's facing from the camera (0: towards,
180: away), whether the detection's 2D has the person's left and right swapped (against the true projections) and
whether the fit mirrored it; then the median depth error per group and the fits turned over 45 deg per cause.

--ablations runs the contextual monocular table's rows (the variants of evaluation/episode/ablations.py that have a
monocular row: no context, + camera, + body scale, + structure, all) on linked copies under --work and prints
cross-shot PCK@0.5, pelvis distance error and MPJPE per row, as `sitcoms3d report` does, without the other tables.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

SHOULDER_L, SHOULDER_R = 5, 6

from bench.common import write_result  # noqa: E402
from evaluation.episode.ablations import HumansVariant, humans_variants, run_ablations  # noqa: E402
from evaluation.episode.cross_shot import score_cross_shot  # noqa: E402
from evaluation.episode.score import HIP_L, HIP_R, score_cameras, truth_matches  # noqa: E402
from services.humans import skeleton  # noqa: E402
from services.humans.fit.init import CONTACT_JOINTS  # noqa: E402
from shared.contracts import artifacts as keys  # noqa: E402
from shared.contracts.cameras import CamerasFile  # noqa: E402
from shared.contracts.humans import HumansFile  # noqa: E402
from shared.contracts.synthetic_truth import SyntheticTruth  # noqa: E402
from shared.store.local import LocalStore  # noqa: E402


def _heading_deg(joints: np.ndarray) -> float:
    v = joints[HIP_L] - joints[HIP_R]
    return float(np.degrees(np.arctan2(v[1], v[0])))


def _facing_camera_deg(joints: np.ndarray, centre: np.ndarray) -> float:
    """Angle (about z, the truth's up) between the body's forward and the way to the camera: 0 faces it, 180 away."""
    left = (joints[HIP_L] - joints[HIP_R]) + (joints[SHOULDER_L] - joints[SHOULDER_R])
    fwd = np.cross(left, [0.0, 0.0, 1.0])[:2]
    to_cam = (centre - joints[[HIP_L, HIP_R]].mean(0))[:2]
    cos = float(fwd @ to_cam / max(np.linalg.norm(fwd) * np.linalg.norm(to_cam), 1e-9))
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def _swapped_2d(keypoints: np.ndarray, person) -> bool:
    """Whether the detection's left/right labels fit the true projections better mirrored (median pixel error over
    the sided joints seen under both labellings)."""
    true_px, seen = np.asarray(person.joints_px), (keypoints[:, 2] > 0) & np.asarray(person.joint_visible)
    flip = np.asarray(skeleton.FLIP)
    both = seen & seen[flip] & (flip != np.arange(len(flip)))
    if both.sum() < 4:
        return False
    as_is = np.median(np.linalg.norm(keypoints[both, :2] - true_px[both], axis=1))
    other = np.median(np.linalg.norm(keypoints[flip][both, :2] - true_px[both], axis=1))
    return bool(other < as_is)


def fit_rows(humans: HumansFile, estimated: CamerasFile, truth: SyntheticTruth) -> list[dict]:
    """One row per monocular fit matched to a true person (truth frame: z up, metres)."""
    _, sim = score_cameras(estimated, truth)
    if sim is None:
        raise SystemExit("too few registered cameras to align the result with the truth")
    heights = {a.actor_id: a.height_m for a in truth.actors}
    true_cams = truth.cameras.by_name()
    rows = []
    for fh in humans.frames:
        if fh.image_name not in true_cams:
            continue
        found = truth_matches(truth, fh.image_name, [np.asarray(p.keypoints) for p in fh.people])
        centre = true_cams[fh.image_name].c2w()[:3, 3]
        for d, p in enumerate(fh.people):
            if p.method != "monocular" or d not in found:
                continue
            t = found[d]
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
                "true_facing_camera_deg": _facing_camera_deg(g, centre), "swapped_2d": _swapped_2d(kp, t),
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


def turned_groups(rows: list[dict], over_deg: float = 45.0) -> dict[str, dict[str, int]]:
    """Fits turned over `over_deg` from the truth's heading, per cause: the detection's 2D left/right swapped or
    not, the person facing the camera (true facing under 90 deg) or away, the fit flipped or not."""
    keyed = {"swapped_2d": lambda r: str(r["swapped_2d"]),
             "faces": lambda r: "towards" if r["true_facing_camera_deg"] < 90 else "away",
             "flipped": lambda r: str(r["flipped"])}
    out = {}
    for name, key in keyed.items():
        by: dict[str, list[bool]] = defaultdict(list)
        for r in rows:
            by[key(r)].append(abs(r["heading_error_deg"]) > over_deg)
        out[name] = {k: {"fits": len(v), "turned": int(sum(v))} for k, v in sorted(by.items())}
    return out


def ablation_rows(demo: Path, work: Path, truth: SyntheticTruth) -> list[dict]:
    """The contextual monocular table of a finished demo: its variants rerun, one row each."""
    base = json.loads((demo / "demo_report.json").read_text())["options"]
    variants = [v for v in humans_variants(truth.width, truth.height) if "monocular" in v.rows]
    report = run_ablations(demo, work, truth, base, variants)
    rows = []
    for v in report.variants:
        m = v.monocular
        rows.append({"row": v.rows["monocular"], "variant": v.name, "failed": v.failed, "seconds": round(v.seconds, 1),
                     "pck_at_0_5": None if m is None else m.pck_at_0_5,
                     "pelvis_distance_error_cm": None if m is None else m.pelvis_distance_error_cm,
                     "mpjpe_mm": None if m is None else m.mpjpe_mm, "scored": None if m is None else m.scored})
    print(f"{'contextual monocular':<40}{'PCK@0.5':>9}{'pelvis cm':>11}{'MPJPE mm':>10}{'scored':>8}")
    fmt = lambda x, f: "-" if x is None else format(x, f)  # noqa: E731
    for r in rows:
        print(f"{r['row']:<40}{fmt(r['pck_at_0_5'] and 100 * r['pck_at_0_5'], '9.1f')}"
              f"{fmt(r['pelvis_distance_error_cm'], '11.1f')}{fmt(r['mpjpe_mm'], '10.0f')}{fmt(r['scored'], '8d')}"
              + (f"  FAILED {r['failed'].splitlines()[0]}" if r["failed"] else ""))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo", type=Path)
    ap.add_argument("--rerun", default=None, help="name of a humans-stage rerun on a linked copy (needs --work)")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--humans", default="{}", help="JSON overrides of the humans stage's options for the rerun")
    ap.add_argument("--result", type=Path, default=None, help="score this store (a rerun of the same demo) instead")
    ap.add_argument("--ablations", action="store_true", help="the contextual monocular table's rows (needs --work)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    truth = SyntheticTruth.model_validate_json((args.demo / "truth" / "truth.json").read_text())
    if args.ablations:
        if args.work is None:
            raise SystemExit("--ablations needs --work")
        write_result({"demo": str(args.demo), "ablations": ablation_rows(args.demo, args.work, truth)}, args.out,
                     "sitcom_monocular_ablations")
        return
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
          f"{'feet det/vis':>13}{'gap':>7}{'heading':>8}{'faces':>6}{'swap':>5}{'flip':>5}")
    for r in rows:
        gap = "" if r["support_gap_m"] is None else f"{r['support_gap_m']:+.2f}"
        print(f"{r['image']:<24}{r['track']:>6}{r['actor']:>6} {r['action']:<9}{r['depth_error_m']:>+10.2f}"
              f"{r['height_m']:>7.2f}/{r['true_height_m']:.2f}{r['shape_from']:>12}"
              f"{r['contact_joints_detected']:>7}/{r['contact_joints_visible']:<5}{gap:>7}{r['heading_error_deg']:>+8.0f}"
              f"{r['true_facing_camera_deg']:>6.0f}{'y' if r['swapped_2d'] else '':>5}{'y' if r['flipped'] else '':>5}")
    g = groups(rows)
    for name, by in g.items():
        print(f"{name}: " + ", ".join(f"{k} {v['median_abs_depth_error_cm']} cm ({v['fits']})" for k, v in by.items()))
    turned = sum(abs(r["heading_error_deg"]) > 45 for r in rows)
    tg = turned_groups(rows)
    for name, by in tg.items():
        print(f"turned over 45 deg by {name}: " + ", ".join(f"{k} {v['turned']}/{v['fits']}" for k, v in by.items()))
    print(f"cross-shot PCK@0.5 {cross.pck_at_0_5}, pelvis distance error {cross.pelvis_distance_error_cm} cm, "
          f"MPJPE {cross.mpjpe_mm} mm; {turned} of {len(rows)} fits turned over 45 deg")
    write_result({"demo": str(args.demo), "rerun": args.rerun, "humans": json.loads(args.humans),
                  "cross_shot": cross.model_dump(), "groups": g, "turned_over_45_deg": turned,
                  "turned_groups": tg, "fits": rows},
                 args.out, "sitcom_monocular")


if __name__ == "__main__":
    main()
