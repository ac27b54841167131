"""Score reruns of a finished demo side by side against its truth: the demo's own table (`sitcoms3d demo`'s rows) for
each result folder, and the monocular and multi-shot pelvis errors over the people every result fits, so that an
option's effect on the people found can be told from its effect on the people placed.

    cp -al out/demo/result W/off/result && rm -rf W/off/result/humans W/off/result/analytics
    sitcoms3d run out/demo/episode --out W/off/result --stages humans,analytics \\
        --options '{"preset": "quick", "nerf": {"heldout_renders": 3}, "humans": {"keypoints": {"track_gaps": {"enabled": false}}}}'
    python -m bench.sitcom.rescore out/demo --result out/demo/result --result W/off/result

(`--options` as the demo's `demo_report.json` gives them, plus the change to measure.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from bench.common import write_result
from evaluation.episode.score import (
    HIP_L,
    HIP_R,
    align_cameras,
    score_episode,
    truth_matches,
)
from services.cli.demo import report_rows
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.synthetic.sitcom import load_truth


def pelvis_errors(result: Path, truth) -> dict[tuple[str, int], tuple[str, float]]:
    """(frame, actor) -> (fit method, top-down pelvis error in cm) of every fit matched to a true person."""
    estimated = CamerasFile.model_validate_json((result / "cameras.json").read_text())
    sim, _ = align_cameras(estimated, truth.cameras)
    humans = HumansFile.model_validate_json((result / "humans" / "humans.json").read_text())
    out = {}
    for fh in humans.frames:
        for d, person in truth_matches(truth, fh.image_name, [np.asarray(p.keypoints) for p in fh.people]).items():
            fit = fh.people[d]
            j, g = sim.apply(np.asarray(fit.joints_world)), np.asarray(person.joints_world)
            error = np.linalg.norm((j[[HIP_L, HIP_R]].mean(0) - g[[HIP_L, HIP_R]].mean(0))[:2])
            out[(fh.image_name, person.actor_id)] = (fit.method, float(100 * error))
    return out


def common_people(errors: list[dict]) -> dict:
    """Per method, the median pelvis error of each result over the people all results fit by that method in the
    first; and the people each result fits that the first does not."""
    common = set.intersection(*(set(e) for e in errors))
    out: dict = {}
    for method in ("monocular", "multishot"):
        keys = [k for k in common if errors[0][k][0] == method]
        out[method] = {"people": len(keys),
                       "median_cm": [float(np.median([e[k][1] for k in keys])) if keys else None for e in errors]}
    out["only_in"] = [[{"frame": k[0], "actor": k[1], "method": e[k][0], "pelvis_cm": round(e[k][1], 1)}
                       for k in sorted(set(e) - set(errors[0]))] for e in errors]
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo", type=Path, help="a sitcoms3d demo output (its truth/)")
    ap.add_argument("--result", type=Path, action="append", help="a result folder (repeat; default DEMO/result)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    results = args.result or [args.demo / "result"]
    truth = load_truth(args.demo / "truth" / "truth.json")
    scores = [score_episode(r, truth, args.demo / "truth") for r in results]
    tables = [report_rows(s) for s in scores]
    width = max(len(f"{section}  {name}") for section, name, _ in tables[0])
    print(f"{'':<{width}}  " + "  ".join(str(r) for r in results))
    for i, (section, name, value) in enumerate(tables[0]):
        # rows of one section line up (their labels carry each result's own counts)
        others = [t[i][2] if i < len(t) and t[i][0] == section else "?" for t in tables[1:]]
        print(f"{section + '  ' + name:<{width}}  " + "  ".join([value, *others]))
    people = common_people([pelvis_errors(r, truth) for r in results]) if len(results) > 1 else None
    if people is not None:
        for method in ("monocular", "multishot"):
            row = people[method]
            medians = "  ".join("-" if m is None else f"{m:.1f} cm" for m in row["median_cm"])
            print(f"pelvis median over the {row['people']} {method} people every result fits: {medians}")
        for r, only in zip(results, people["only_in"]):
            if only:
                print(f"fitted only in {r}: " + ", ".join(f"{o['frame']} actor {o['actor']} ({o['method']}, "
                                                         f"{o['pelvis_cm']} cm)" for o in only))
    result = {"demo": str(args.demo), "results": [str(r) for r in results],
              "scores": [s.model_dump(mode="json") for s in scores], "common_people": people}
    write_result(result, args.out, "sitcom_rescore")
    return result


if __name__ == "__main__":
    main()
