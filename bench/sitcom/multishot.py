"""The calibrated multi-shot fits of a finished demo: issue 12's multi-shot table, the people's heights, and each
multi-shot fit against its actor.

    python -m bench.sitcom.multishot DEMO                      # the demo's own result, scored
    python -m bench.sitcom.multishot DEMO --work DIR [--variants ours,no_glob,...] [--humans JSON] [--out FILE]

DEMO is a `sitcoms3d demo` output (result/, truth/, demo_report.json). With --work the humans stage runs again,
once per variant, on a hard-linked copy of the demo's store under DIR, with the demo's detected 2D and its options
(evaluation/episode/ablations.py, as `sitcoms3d report` runs its ablations; --humans overrides are merged into
every variant; the monocular fits are skipped unless --with-monocular: `humans.monocular_fits`), so this
checkout's stage is what is measured. Variants: the multi-shot rows of the report's table
(`ours`, `uncalibrated`, `no_glob`, `no_shape_prior`, `no_structure`) and `no_seated` (ours without the seated
hypothesis: what it costs and gives). Per variant: the multi-shot MPJPE / PA-MPJPE / root-relative / top-down pelvis
error and re-ID F1, the heights (all tracks, from a shot change, with the true world scale, scale-free), the
stage's multi-shot seconds (the machine's load makes a time comparable only with one measured in the same run);
then, per multi-shot fit matched to an actor, its MPJPE, leg error (knees, ankles, feet), pelvis error and height,
and per joint over the fits the error along the true camera's ray (depth) and across it (image plane).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from bench.common import write_result
from evaluation.episode.ablations import HumansVariant, humans_variants, run_ablations
from evaluation.episode.score import (
    HIP_L,
    HIP_R,
    score_cameras,
    score_heights,
    score_people,
    truth_matches,
)
from services.humans import skeleton
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile, PeopleFile
from shared.contracts.synthetic_truth import SyntheticTruth
from shared.stage_contract import deep_merge
from shared.store.local import LocalStore

LEGS = [skeleton.JOINT_INDEX[n] for n in ("left_knee", "right_knee", "left_ankle", "right_ankle")] + list(skeleton.FEET)
MULTISHOT_ROWS = ("ours", "uncalibrated", "no_glob", "no_shape_prior", "no_structure")


def variants(names: list[str], width: int, height: int, humans: dict) -> list[HumansVariant]:
    known = {v.name: v for v in humans_variants(width, height) if v.name in MULTISHOT_ROWS}
    known["no_seated"] = HumansVariant(name="no_seated", rows={"multishot": "ours without the seated hypothesis"},
                                       humans={"multishot": {"seated_hypothesis": False}})
    unknown = set(names) - set(known)
    if unknown:
        raise SystemExit(f"unknown variants {sorted(unknown)}; known: {sorted(known)}")
    return [known[n].model_copy(update={"humans": deep_merge(known[n].humans, humans)}) for n in names]


def fit_rows(humans: HumansFile, estimated: CamerasFile, truth: SyntheticTruth, camera_frame: bool = False) -> list[dict]:
    """One row per multi-shot fit matched to a true person (truth frame: z up, metres)."""
    from evaluation.episode.cross_shot import fits_in_world

    _, sim = score_cameras(estimated, truth)
    if sim is None:
        raise SystemExit("too few registered cameras to align the result with the truth")
    if camera_frame:
        humans = fits_in_world(humans, estimated, frozenset({"multishot"}))
    heights = {a.actor_id: a.height_m for a in truth.actors}
    centres = {f.image_name: f.c2w()[:3, 3] for f in truth.cameras.frames}
    rows = []
    for fh in humans.frames:
        found = truth_matches(truth, fh.image_name, [np.asarray(p.keypoints) for p in fh.people])
        for d, p in enumerate(fh.people):
            if p.method != "multishot" or d not in found:
                continue
            t = found[d]
            j, g = sim.apply(np.asarray(p.joints_world)), np.asarray(t.joints_world)
            err = np.linalg.norm(j - g, axis=1)
            depth, plane = depth_and_plane(j - g, g, centres[fh.image_name])
            pel, pel_t = j[[HIP_L, HIP_R]].mean(0), g[[HIP_L, HIP_R]].mean(0)
            rows.append({"image": fh.image_name, "track": p.track_id, "actor": t.actor_id, "action": t.action,
                         "mpjpe_mm": float(1000 * err.mean()), "legs_mm": float(1000 * err[LEGS].mean()),
                         "joint_mm": (1000 * err).round(1).tolist(), "joint_depth_mm": (1000 * depth).round(1).tolist(),
                         "joint_plane_mm": (1000 * plane).round(1).tolist(),
                         "pelvis_top_down_cm": float(100 * np.linalg.norm((pel - pel_t)[:2])),
                         "pelvis_height_error_cm": float(100 * (pel[2] - pel_t[2])),
                         "height_m": p.height_m, "true_height_m": heights[t.actor_id]})
    return rows


def depth_and_plane(err: np.ndarray, joints: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per joint [23] the error `err` [23,3] along the frame's true camera ray through the true joint (signed:
    positive = too far) and its size across the ray (the image plane's share)."""
    ray = joints - centre
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    along = (err * ray).sum(1)
    return along, np.linalg.norm(err - along[:, None] * ray, axis=1)


def joint_table(fits: list[dict]) -> None:
    """Per joint over the fits: mean error, mean |depth| and across-ray error, and the signed mean depth."""
    e, d, p = (np.array([f[k] for f in fits]) for k in ("joint_mm", "joint_depth_mm", "joint_plane_mm"))
    print(f"  {'joint':<18}{'MPJPE':>8}{'|depth|':>9}{'depth':>8}{'plane':>8}   (mm, mean over {len(fits)} fits)")
    for k, name in enumerate(skeleton.JOINT_NAMES):
        print(f"  {name:<18}{e[:, k].mean():>8.0f}{np.abs(d[:, k]).mean():>9.0f}{d[:, k].mean():>8.0f}{p[:, k].mean():>8.0f}")
    print(f"  {'all':<18}{e.mean():>8.0f}{np.abs(d).mean():>9.0f}{d.mean():>8.0f}{p.mean():>8.0f}")


def score_result(result: Path, truth: SyntheticTruth, camera_frame: bool = False) -> dict:
    """Heights, per-fit rows and the stage's timings of one humans result."""
    store = LocalStore(result)
    estimated = store.get_model(keys.CAMERAS, CamerasFile)
    humans = store.get_model(keys.HUMANS, HumansFile)
    _, sim = score_cameras(estimated, truth)
    assert sim is not None
    people, track_actors = score_people(humans, truth, sim)
    heights = score_heights(store.get_model(keys.HUMANS_PEOPLE, PeopleFile), track_actors, truth, sim.scale)
    timings = store.get_json(keys.HUMANS_REPORT).get("timings_s", {}) if store.exists(keys.HUMANS_REPORT) else {}
    return {"multishot": next((p.model_dump() for p in people if p.method == "multishot"), None),
            "heights": heights.model_dump(), "fits": fit_rows(humans, estimated, truth, camera_frame), "timings_s": timings}


def _f(v, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def print_tables(rows: dict[str, dict]) -> None:
    print(f"\n{'variant':<44}{'fits':>5}{'MPJPE':>8}{'PA':>7}{'root':>7}{'pelvis cm':>10}{'re-ID F1':>9}"
          f"{'h all':>7}{'h shot':>7}{'h true-sc':>10}{'h rel %':>8}{'multishot s':>12}")
    for name, r in rows.items():
        if r.get("failed"):
            print(f"{name:<44} failed: {r['failed'].splitlines()[0]}")
            continue
        m, h = r["multishot"] or {}, r["heights"]
        print(f"{r['label'][:43]:<44}{m.get('matched', 0):>5}{_f(m.get('mpjpe_mm'), '.1f'):>8}"
              f"{_f(m.get('pa_mpjpe_mm'), '.1f'):>7}{_f(m.get('root_relative_mpjpe_mm'), '.1f'):>7}"
              f"{_f(m.get('pelvis_top_down_error_cm'), '.1f'):>10}{_f(r.get('reid_f1'), '.3f'):>9}"
              f"{_f(h['median_abs_error_cm'], '.1f'):>7}{_f(h['median_abs_error_cm_shot_change'], '.1f'):>7}"
              f"{_f(h['median_abs_error_cm_shot_change_true_scale'], '.1f'):>10}"
              f"{_f(h['median_relative_error_pct_shot_change'], '.1f'):>8}{_f(r['timings_s'].get('multishot_s'), '.1f'):>12}")
    print("(heights: median |error| cm over all tracks / the tracks with a shot-change height / those with the true "
          "world scale; scale-free relative %; seconds on a shared machine: compare within one run only)")
    for name, r in rows.items():
        if r.get("failed"):
            continue
        print(f"\n{name}: multi-shot fits")
        print(f"  {'image':<28}{'actor':>6}{'action':>10}{'MPJPE':>8}{'legs':>8}{'pelvis cm':>10}{'pelvis dz':>10}"
              f"{'height':>8}{'true':>7}")
        for f in sorted(r["fits"], key=lambda f: (f["actor"], f["image"])):
            print(f"  {f['image'][:27]:<28}{f['actor']:>6}{f['action']:>10}{f['mpjpe_mm']:>8.0f}{f['legs_mm']:>8.0f}"
                  f"{f['pelvis_top_down_cm']:>10.1f}{f['pelvis_height_error_cm']:>10.1f}{f['height_m']:>8.3f}"
                  f"{f['true_height_m']:>7.3f}")
        if r["fits"]:
            print(f"\n{name}: per joint")
            joint_table(r["fits"])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("demo", type=Path)
    ap.add_argument("--work", type=Path, default=None, help="rerun the humans stage per variant under this folder")
    ap.add_argument("--variants", default="ours", help=f"comma-separated: {', '.join(MULTISHOT_ROWS)}, no_seated")
    ap.add_argument("--humans", default="{}", help="JSON overrides of the humans stage's options, every variant")
    ap.add_argument("--with-monocular", action="store_true",
                    help="rerun the monocular fits too (humans.monocular_fits; off: the multi-shot fits alone, faster)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    truth = SyntheticTruth.model_validate_json((args.demo / "truth" / "truth.json").read_text())
    rows: dict[str, dict] = {}
    if args.work is None:
        rows["demo"] = {"label": "the demo's own result", **score_result(args.demo / "result", truth)}
    else:
        overrides = deep_merge({} if args.with_monocular else {"monocular_fits": False}, json.loads(args.humans))
        chosen = variants([v for v in args.variants.split(",") if v], truth.width, truth.height, overrides)
        base = json.loads((args.demo / "demo_report.json").read_text())["options"]
        report = run_ablations(args.demo, args.work, truth, base, chosen, progress=True)
        for v, res in zip(chosen, report.variants):
            row = {"label": v.rows["multishot"], "seconds": res.seconds, "failed": res.failed,
                   "reid_f1": None if res.reid is None else res.reid.f1, "options": res.options}
            if res.failed is None:
                row.update(score_result(args.work / v.name / "result", truth, "multishot" in v.camera_frame_methods))
                row["multishot"] = None if res.multishot is None else res.multishot.model_dump()
            rows[v.name] = row
    print_tables(rows)
    write_result({"demo": str(args.demo), "variants": rows}, args.out, "sitcom_multishot")


if __name__ == "__main__":
    main()
