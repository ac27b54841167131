"""The density grid's quality as the NeRF stage measures it, stored in the grid file, and the humans stage
turning E_structure off for a grid it cannot trust."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from services.humans.config import HumansStageConfig
from services.humans.inputs import load_structure, read_grid
from shared.contracts import artifacts as keys
from shared.geometry.conventions import look_at
from shared.geometry.density_grid import DensityGrid, assess_grid, ray_termination_depth
from shared.stage_context import SilentContext
from shared.store.local import LocalStore

VOXEL = 0.05
K = np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]])


def room(fog: float = 0.0) -> DensityGrid:
    """A 4 x 3 x 4 m box of air (plus `fog` per metre) with an opaque back wall at z = 1.8."""
    grid = DensityGrid.from_box(np.array([-2.0, -1.5, -2.0]), np.array([2.0, 1.5, 2.0]), VOXEL)
    z = grid.voxel_centers_world()[:, 2].reshape(grid.sigma.shape)
    sigma = np.where(z >= 1.8, 200.0, fog).astype(np.float32)
    return DensityGrid.create(sigma, grid.world_to_grid)


def cameras() -> tuple[np.ndarray, np.ndarray, list[tuple[int, int]]]:
    c2w = np.stack([look_at(np.array([x, 0.0, -1.5]), np.array([x, 0.0, 1.9]), up=np.array([0.0, -1.0, 0.0]))
                    for x in (-0.5, 0.0, 0.5)])
    return np.stack([K] * 3), c2w, [(64, 48)] * 3


def wall_points(n: int = 300) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.stack([rng.uniform(-1.0, 1.0, n), rng.uniform(-0.6, 0.6, n), np.full(n, 1.82)], axis=1)


def test_a_clear_room_is_trusted_and_fog_is_not() -> None:
    Ks, c2w, sizes = cameras()
    clear = assess_grid(room(), Ks, c2w, sizes, wall_points())
    assert clear.trusted and clear.points_hidden == 0.0 and clear.points_checked == 300
    assert 0.0 < clear.opaque_seen < 0.3
    foggy = assess_grid(room(fog=3.0), Ks, c2w, sizes, wall_points())  # 3/m: 3.3 m of air is 99.99 % opaque
    assert not foggy.trusted and foggy.points_hidden == 1.0 and "fog" in foggy.reason
    no_points = assess_grid(room(fog=3.0), Ks, c2w, sizes, None)  # decided on the opaque share alone
    assert not no_points.trusted and no_points.points_hidden is None and no_points.opaque_seen > 0.9


def test_matter_under_the_floor_is_not_seen() -> None:
    """A clear room whose floor (y >= 0.1, the cameras' down) is solid below it: the volume under the floor is framed
    but never seen, so it is no fog (framed voxels alone: 54 % opaque, over the 50 % bar)."""
    grid = room()
    y = grid.voxel_centers_world()[:, 1].reshape(grid.sigma.shape)
    grid = DensityGrid.create(np.where(y >= 0.1, 200.0, grid.sigma).astype(np.float32), grid.world_to_grid)
    Ks, c2w, sizes = cameras()
    quality = assess_grid(grid, Ks, c2w, sizes, None)
    assert quality.trusted and quality.opaque_seen < 0.3, quality.reason


def test_cameras_that_see_no_voxel_give_that_reason_not_fog() -> None:
    Ks, c2w, sizes = cameras()
    away = c2w.copy()
    away[:, :3, 3] += [0.0, 0.0, -20.0]  # 20 m behind the room ...
    away[:, :3, 2] *= -1  # ... looking away from it
    away[:, :3, 0] *= -1
    quality = assess_grid(room(), Ks, away, sizes, wall_points())
    assert not quality.trusted and quality.voxels_seen == 0
    assert "no grid voxel inside any camera's view" in quality.reason and "fog" not in quality.reason


def test_points_outside_the_grid_leave_the_voxels_decision() -> None:
    """Sparse points that lie outside the grid (none checkable) do not make the framed volume look unframed: a clear
    room is still trusted, decided on its opaque share."""
    Ks, c2w, sizes = cameras()
    quality = assess_grid(room(), Ks, c2w, sizes, wall_points() + [0.0, 0.0, 10.0])
    assert quality.trusted and quality.points_checked == 0 and quality.points_hidden is None, quality.reason


def test_ray_termination_depth_finds_the_wall() -> None:
    o = np.zeros((2, 3)) + [0.0, 0.0, -1.5]
    d = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    t = ray_termination_depth(room(), o, d, np.array([5.0, 1.0]))
    assert abs(t[0] - 3.3) <= VOXEL and np.isinf(t[1])


def test_the_episode_scores_grid_depth_is_the_grid_marchers_depth() -> None:
    """evaluation/episode/score.grid_depth marches with ray_termination_depth (the synthetic density bench's):
    camera-z depth of the wall straight ahead, the same at every pixel of a camera facing it."""
    from evaluation.episode.score import grid_depth
    from shared.contracts.cameras import CameraFrame

    Ks, c2w, sizes = cameras()
    cam = CameraFrame(image_name="f.png", width=64, height=48, intrinsics=K.tolist(), camtoworld=c2w[1].tolist(),
                      registered=True)
    depth = grid_depth(room(), cam, 32, 24)  # at half the resolution: K scaled
    assert depth.shape == (24, 32) and np.all(np.abs(depth - 3.3) <= VOXEL)
    for row, col in ((0, 0), (12, 16), (23, 31)):
        ray = np.linalg.inv(np.diag([0.5, 0.5, 1.0]) @ K) @ [col + 0.5, row + 0.5, 1.0]
        unit = c2w[1, :3, :3] @ ray / np.linalg.norm(ray)
        t = ray_termination_depth(room(), c2w[1, :3, 3][None], unit[None], np.array([10.0]))[0]
        assert depth[row, col] == pytest.approx(t / np.linalg.norm(ray), abs=1e-9)


def test_quality_travels_in_the_grid_file(tmp_path) -> None:
    Ks, c2w, sizes = cameras()
    grid = replace(room(), quality=assess_grid(room(), Ks, c2w, sizes, wall_points()))
    grid.save(tmp_path / "g.npz")
    assert DensityGrid.load(tmp_path / "g.npz").quality == grid.quality
    room().save(tmp_path / "plain.npz")
    assert DensityGrid.load(tmp_path / "plain.npz").quality is None  # grids of older runs still load


@pytest.mark.parametrize("fog, used", [(0.0, True), (3.0, False)])
def test_humans_stage_uses_only_a_trusted_grid(tmp_path, fog, used) -> None:
    Ks, c2w, sizes = cameras()
    grid = replace(room(fog), quality=assess_grid(room(fog), Ks, c2w, sizes, wall_points()))
    store = LocalStore(tmp_path / "store")
    grid.save(tmp_path / "g.npz")
    store.put_file(keys.NERF_DENSITY_GRID, tmp_path / "g.npz")
    ctx = SilentContext()
    term = load_structure(HumansStageConfig(), read_grid(HumansStageConfig(), store, tmp_path), ctx)
    assert (term is not None) == used
    assert used or any("not trusted" in w for w in ctx.warnings)
