"""`sitcoms3d demo`: a synthetic episode with ground truth, reconstructed by the real pipeline, then scored."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from services.pipeline.embedded import run_embedded
from shared.contracts.cameras import CamerasFile
from shared.geometry.camera_metrics import compare_camera_files
from shared.synthetic import SyntheticEpisodeConfig, generate_episode


def run_demo(out: Path, seed: int = 0, progress: bool = True) -> int:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    episode = generate_episode(out / "episode", SyntheticEpisodeConfig(seed=seed))
    # keep the ground truth beside the episode, not in it: the pipeline must not see it
    shutil.rmtree(out / "ground_truth", ignore_errors=True)
    shutil.move(str(episode.root / "ground_truth"), str(out / "ground_truth"))
    t_gen = time.perf_counter() - t0
    print(f"generated {len(episode.images)} frames in {t_gen:.1f} s under {episode.root}")
    t0 = time.perf_counter()
    shutil.rmtree(out / "result", ignore_errors=True)  # a fresh episode: nothing of an earlier run is reused
    run_embedded(episode.root, out / "result", ["sfm"], progress=progress)
    t_sfm = time.perf_counter() - t0
    estimated = CamerasFile.model_validate_json((out / "result" / "cameras.json").read_text())
    registered = len(estimated.registered())
    errors, _ = compare_camera_files(estimated, episode.cameras)
    rows = [
        ("frames registered", f"{registered} / {len(estimated.frames)}"),
        ("median rotation error", f"{errors.median_rotation_deg:.3f} deg"),
        ("median centre error", f"{errors.median_center_error_pct_of_spread:.3f} % of camera spread"),
        ("median focal error", f"{errors.median_focal_error_pct:.3f} %"),
        ("ingest + SfM wall time", f"{t_sfm:.1f} s"),
    ]
    width = max(len(r[0]) for r in rows)
    print("\nsitcoms3d demo: cameras against ground truth (after a similarity alignment)")
    for name, value in rows:
        print(f"  {name:<{width}}  {value}")
    report = {"registered": registered, "frames": len(estimated.frames), "sfm_seconds": t_sfm,
              "errors": errors.model_dump(exclude={"per_frame"})}
    (out / "demo_report.json").write_text(json.dumps(report, indent=1))
    print(f"\nartifacts: {out / 'result'}  ground truth: {out / 'ground_truth'}  report: {out / 'demo_report.json'}")
    return 0 if registered >= 3 else 1
