"""The analytics stage: gaze and cinematography from the fitted people and the cameras.

`main(conf, run)` reads `humans/humans.json` (each fit's face score too, from the humans stage's keypoint pass) and
`cameras.json` (and, when there, the NeRF's density grid for set targets and the SfM points for the floor), and
writes `analytics/gaze.json` (a gaze ray and target per fitted person per frame, the rays followed across each cut),
the PNG plots under `analytics/plots/`, and `analytics/analytics.json` last (per-frame camera and shot figures, per-shot statistics and "looks at" rows,
episode statistics). Distances are in metres where humans.json gives the world's scale, else in world units.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from services.analytics.cinematography.episode import cinematography
from services.analytics.cinematography.plots import plots
from services.analytics.config import AnalyticsConfig
from services.analytics.gaze.episode import episode_gaze, frame_seconds, looks_at_table
from services.analytics.inputs import find_floor, frame_camera, world_units
from services.humans.body.anny import AnnyBody
from services.sfm.ply import read_ply_points
from shared.contracts import artifacts as keys
from shared.contracts.analytics import AnalyticsFile
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import HumansFile
from shared.contracts.jobs import Stage
from shared.errors import InputError, MissingArtifact
from shared.geometry.density_grid import DensityGrid
from shared.stage_context import StageContext
from shared.stage_contract import StageRun, StageSpec, StageSummary
from shared.store.base import ObjectStore


class AnalyticsSummary(StageSummary):
    frames: int
    gazes: int
    person_targets: int
    set_targets: int
    cut_rays: int  # rays followed across a cut
    shots: int
    units: str
    floor_source: str | None
    timings_s: dict[str, float] = {}


def _grid(conf: AnalyticsConfig, store: ObjectStore, ctx: StageContext, work_dir: Path) -> DensityGrid | None:
    if not conf.use_density_grid or not store.exists(keys.NERF_DENSITY_GRID):
        return None
    grid = DensityGrid.load(store.get_file(keys.NERF_DENSITY_GRID, work_dir / "density_grid.npz"))
    if grid.quality is not None and not grid.quality.trusted:
        ctx.warn(f"the density grid is not trusted as the set's geometry ({grid.quality.reason}): no set targets")
        return None
    return grid


def _points(store: ObjectStore, ctx: StageContext, work_dir: Path) -> np.ndarray | None:
    if not store.exists(keys.SPARSE_POINTS):
        return None
    try:
        return read_ply_points(store.get_file(keys.SPARSE_POINTS, work_dir / "points3d.ply"))
    except (ValueError, StopIteration) as exc:
        ctx.warn(f"the SfM points could not be read ({exc}): the floor comes from the people's feet")
        return None


def main(conf: AnalyticsConfig, run: StageRun, body: AnnyBody | None = None) -> AnalyticsSummary:
    """Run the stage (module docstring). `body`: an anny body model already built (tests, benchmarks)."""
    store, ctx, timings = run.store, run.ctx, {}
    for key in (keys.HUMANS, keys.CAMERAS):
        if not store.exists(key):
            raise MissingArtifact(f"analytics needs {key}: run the humans stage first")
    t0 = time.perf_counter()
    humans = store.get_model(keys.HUMANS, HumansFile)
    by_name = store.get_model(keys.CAMERAS, CamerasFile).by_name()
    missing = [f.image_name for f in humans.frames if f.image_name not in by_name]
    if missing:
        raise InputError(f"humans.json has frames cameras.json lacks: {missing[:5]}")
    if humans.body_model != "AnnyBody":
        raise InputError(f"gaze needs the fitted anny head; humans.json was fitted with {humans.body_model}")
    cameras = [frame_camera(by_name[f.image_name], f) for f in humans.frames]
    units, metres_per_unit = world_units(humans)
    grid = _grid(conf, store, ctx, run.work_dir)
    floor = find_floor([c for f, c in zip(humans.frames, cameras) if f.calibrated], humans,
                       _points(store, ctx, run.work_dir))
    timings["read_s"] = time.perf_counter() - t0
    ctx.progress(0.1, "gaze")

    t0 = time.perf_counter()
    model = body if body is not None else AnnyBody()
    timings["body_model_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    gaze = episode_gaze(humans, cameras, model, grid, conf.gaze, units, metres_per_unit)
    timings["gaze_s"] = time.perf_counter() - t0
    ctx.progress(0.6, "cinematography")

    t0 = time.perf_counter()
    seconds = frame_seconds(humans)
    frames, shots, episode = cinematography(humans, cameras, floor, metres_per_unit or 1.0, seconds, conf)
    doc = AnalyticsFile(units=units, metres_per_unit=metres_per_unit, up=tuple(float(v) for v in floor.up),
                        floor_height=floor.height, floor_source=floor.source, frames=frames, shots=shots,
                        looks_at=looks_at_table(gaze, seconds), episode=episode)
    timings["cinematography_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    written = [keys.ANALYTICS_GAZE]
    store.put_json(keys.ANALYTICS_GAZE, gaze)
    if conf.plots:
        ctx.progress(0.8, "plots")
        for name, png in plots(doc).items():
            key = f"{keys.ANALYTICS_PLOTS_PREFIX}{name}.png"
            store.put_bytes(key, png)
            doc.plots.append(key)
    written += doc.plots
    timings["plots_s"] = time.perf_counter() - t0
    store.put_json(keys.ANALYTICS, doc)  # last: its presence means the stage finished
    targets = [p.target.kind for f in gaze.frames for p in f.people]
    return AnalyticsSummary(
        artifacts=sorted(written + [keys.ANALYTICS]), frames=len(humans.frames), gazes=len(targets),
        person_targets=targets.count("person"), set_targets=targets.count("set"), cut_rays=len(gaze.shot_changes),
        shots=len(shots), units=units, floor_source=floor.source,
        timings_s={k: round(v, 4) for k, v in timings.items()})


SPEC = StageSpec(
    name=Stage.ANALYTICS,
    config=AnalyticsConfig,
    main=main,
    # Also nerf/density_grid.npz (set targets) and sfm/points3d.ply (the floor) when the stages before made them.
    reads=(keys.HUMANS, keys.CAMERAS),
    writes=(keys.ANALYTICS_GAZE, keys.ANALYTICS_PLOTS_PREFIX, keys.ANALYTICS),
    requires=(Stage.HUMANS,),
    done_key=keys.ANALYTICS,
)
