"""The NeRF stage end to end in the embedded runner, on the synthetic episode (known geometry, known cameras)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from services.nerf.export import write_ply
from services.pipeline.embedded import run_embedded
from shared.contracts import artifacts as keys
from shared.geometry.density_grid import DensityGrid, sample_density

TINY = {"preset": "quick",
        "nerf": {"grid_resolution": 48, "heldout_renders": 2, "video_frames": 4, "video_width": 32,
                 "views": {"max_views": 14}, "checkpoint_sync_s": 0,
                 "trainer": {"max_steps": 300, "time_budget_s": 600, "checkpoint_interval": 100}}}
# Steps, not seconds, bound the run: a loaded CI machine must not change what is tested.


@pytest.fixture(scope="module")
def nerf_out(synthetic_episode, tmp_path_factory):
    root = tmp_path_factory.mktemp("nerf_stage")
    episode = root / "episode"
    shutil.copytree(synthetic_episode.root, episode, ignore=shutil.ignore_patterns("ground_truth"))
    cams = root / "cameras.json"
    cams.write_text(synthetic_episode.cameras.to_json())
    out = root / "out"
    run_embedded(episode, out, ["sfm"], cameras=cams, progress=False)  # known cameras: no reconstruction
    pts = synthetic_episode.scene.sample_surface(4000, np.random.default_rng(0))
    write_ply(out / keys.SPARSE_POINTS, pts, np.zeros((0, 3), dtype=np.int32))
    written = run_embedded(episode, out, ["nerf"], options=TINY, progress=False)
    assert list(written) == ["nerf"]  # ingest and sfm had finished in `out`: not run again
    return out, written["nerf"]


def test_artifacts_and_training_record(nerf_out):
    out, written = nerf_out
    for key in (keys.NERF_VIEWS, keys.NERF_SCENE_BOX, keys.NERF_CHECKPOINT, keys.NERF_DENSITY_GRID,
                keys.NERF_TRAINING, keys.NERF_MESH, keys.NERF_MESH_GLB, keys.NERF_MESH_GLB_COLMAP, keys.NERF_VIDEO):
        assert key in written and (out / key).is_file()
    views = json.loads((out / keys.NERF_VIEWS).read_text())["views"]
    assert len(views) == 14
    training = json.loads((out / keys.NERF_TRAINING).read_text())
    assert training["steps"] == 300 and training["stopped_by"] == "max_steps"
    assert training["curve"][-1]["psnr"] > training["curve"][0]["psnr"] + 3
    renders = sorted(k for k in written if k.startswith(keys.NERF_RENDERS_PREFIX) and k.endswith("_rgb.png"))
    assert len(renders) == 2
    # Render times beside the training time, with what was rendered.
    times = training["renders"]
    assert times["heldout_views"] == 2 and times["heldout_pixels"] > 0 and times["heldout_seconds"] > 0
    assert times["orbit_frames"] == 4 and times["orbit_size"][0] == 32 and times["orbit_seconds"] > 0
    assert times["threads"] == 1  # the trainer's thread policy (at most max_threads, 1 by default)


def visible_points(episode, fraction: float, step: int = 12) -> np.ndarray:
    """Points along the cameras' pixel rays at `fraction` of the true depth of the set (1: on the surface)."""
    out = []
    for frame, depth_path in zip(episode.cameras.frames, episode.depths):
        depth = np.load(depth_path)[::step, ::step]
        v, u = np.nonzero(depth > 0)
        pix = np.stack([(u * step + 0.5), (v * step + 0.5), np.ones(len(u))], axis=1)
        cam = pix @ np.linalg.inv(frame.K()).T * (depth[v, u] * fraction)[:, None]  # z = depth
        c2w = frame.c2w()
        out.append(cam @ c2w[:3, :3].T + c2w[:3, 3])
    return np.concatenate(out)


def test_density_grid_marks_the_set_not_the_air(nerf_out, synthetic_episode):
    out, _ = nerf_out
    grid = DensityGrid.load(out / keys.NERF_DENSITY_GRID)
    assert grid.sigma.shape == (48, 48, 48)
    surface = sample_density(grid, visible_points(synthetic_episode, 1.0))
    air = sample_density(grid, visible_points(synthetic_episode, 0.5))  # seen through by the camera: empty
    assert np.median(surface) > 3 * np.median(air)
    # the stage's own verdict on the grid travels with it: sparse points checked against the cameras' views
    assert grid.quality is not None and grid.quality.points_checked > 100 and grid.quality.voxels_seen > 0


def test_rerun_resumes_from_the_stored_checkpoint(nerf_out, synthetic_episode):
    out, _ = nerf_out
    before = json.loads((out / keys.NERF_TRAINING).read_text())["steps"]
    options = json.loads(json.dumps(TINY))
    options["nerf"]["trainer"]["max_steps"] = 350
    run_embedded(synthetic_episode.root, out, ["nerf"], options=options, progress=False)
    training = json.loads((out / keys.NERF_TRAINING).read_text())
    assert training["resumed_from_step"] == before and training["steps"] > before



def test_training_leaves_denormal_floats_alone_afterwards(nerf_out):
    """Flush-to-zero is process-wide; left on, it broke MediaPipe later in the same process."""
    import torch

    assert float(torch.tensor([1e-40], dtype=torch.float32) * 1.0) > 0.0
