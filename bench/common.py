"""What the benchmarks share: writing their JSON (default bench/results/<name>.json) and a cached SfM run."""

from __future__ import annotations

import json
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"  # the reference data beside the repository


def write_result(result: dict, out: str | None, name: str) -> Path:
    path = Path(out) if out else RESULTS / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1, default=str))
    print(f"wrote {path}")
    return path


def ensure_sfm(episode: Path, sfm_out: Path, options: dict) -> float | None:
    """Run the sfm stage (and ingest, which it requires) on `episode` into `sfm_out` unless it finished there
    before; `options` as `sitcoms3d run --options` takes them (services.pipeline.options.PipelineOptions: a preset
    and per-stage overrides). Returns its wall time (None: cached)."""
    from services.pipeline.embedded import run_embedded
    from shared.contracts import artifacts as keys

    if (sfm_out / keys.CAMERAS).is_file():
        return None
    t0 = time.perf_counter()
    run_embedded(episode, sfm_out, ["sfm"], options=options, progress=False)
    return time.perf_counter() - t0
