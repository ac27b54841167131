"""Generation time of the default sitcom episode (SitcomEpisodeConfig() defaults), step by step.

    python -m bench.sitcom.generate [--out bench/results/sitcom_generate.json] [--repeats 1] [--config '{...}']

The anny body is built (or loaded from its cache) first and timed on its own; each repeat then generates the
episode into a temporary folder. The load average before and after says how busy the machine was."""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time

from bench.common import write_result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=None)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--config", default="{}", help="SitcomEpisodeConfig overrides as JSON (default: none)")
    args = parser.parse_args(argv)

    from services.humans.body.anny import AnnyBody
    from shared.synthetic.sitcom import generate_sitcom_episode, sitcom_config

    config = sitcom_config(json.loads(args.config))
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    body = AnnyBody()
    body_s = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeats):
        with tempfile.TemporaryDirectory(prefix="sitcom-bench-") as tmp:
            episode = generate_sitcom_episode(tmp, config, body)
            runs.append({"seconds": episode.seconds, "frames": len(episode.truth.frames),
                         "shots": len(episode.truth.shots), "timings_s": episode.timings})
    load_after = os.getloadavg()
    best = min(runs, key=lambda r: r["seconds"])
    print(f"default sitcom episode: {best['frames']} frames, {best['shots']} shots, "
          f"{config.width}x{config.height}, supersample {config.supersample}")
    print(f"load average before {load_before[0]:.1f}, after {load_after[0]:.1f} (2 cores: above ~1 the machine is shared)")
    print(f"{'step':<26}{'seconds':>10}")
    print(f"{'anny body (load/build)':<26}{body_s:>10.1f}")
    for step, s in best["timings_s"].items():
        print(f"{step:<26}{s:>10.1f}")
    print(f"{'total (best of ' + str(len(runs)) + ')':<26}{best['seconds']:>10.1f}")
    print(f"{'per frame':<26}{best['seconds'] / best['frames']:>10.2f}")
    write_result({"config": config.model_dump(mode="json"), "anny_body_s": body_s, "runs": runs,
                  "best_s": best["seconds"], "goal_s": 120.0, "loadavg_before": load_before,
                  "loadavg_after": load_after}, args.out, "sitcom_generate")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
