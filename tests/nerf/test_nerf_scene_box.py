from __future__ import annotations

import numpy as np
import torch

from services.nerf.scene_box import SceneBox, SceneBoxConfig, ray_aabb


def test_world_model_round_trip_and_matrices() -> None:
    box = SceneBox(aabb_min=(1.0, -2.0, 0.5), aabb_max=(5.0, 0.0, 2.5))
    pts = np.random.default_rng(0).uniform(-10, 10, (50, 3))
    model = box.world_to_model(pts)
    assert np.allclose(box.model_to_world(model), pts)
    m = box.world_to_model_matrix()
    assert np.allclose(pts @ m[:3, :3].T + m[:3, 3], model)
    assert np.allclose(m @ box.model_to_world_matrix(), np.eye(4))
    t = torch.as_tensor(pts, dtype=torch.float64)
    assert torch.allclose(box.model_to_world(box.world_to_model(t)), t)
    lo, hi = box.model_aabb()
    assert np.allclose(lo, [-1, -0.5, -0.5]) and np.allclose(hi, [1, 0.5, 0.5])  # isotropic: longest side -> [-1, 1]


def test_json_round_trip(tmp_path) -> None:
    box = SceneBox(aabb_min=(1.0, -2.0, 0.5), aabb_max=(5.0, 0.0, 2.5))
    box.save(tmp_path / "box.json")
    assert SceneBox.load(tmp_path / "box.json") == box


def test_percentile_box_ignores_outliers() -> None:
    rng = np.random.default_rng(1)
    pts = np.concatenate([rng.uniform(-1, 1, (2000, 3)), [[1e4, 0, 0], [0, -1e4, 0]]])
    box = SceneBox.from_points(pts, config=SceneBoxConfig(percentile_low=1, percentile_high=99, margin=0.1))
    assert np.all(np.abs(box.aabb_min) < 1.5) and np.all(np.abs(box.aabb_max) < 1.5)
    cams = np.array([[0.0, 0.0, -5.0]])
    with_cams = SceneBox.from_points(pts, cams, SceneBoxConfig(include_cameras=True))
    assert with_cams.aabb_min[2] < -5.0


def test_ray_aabb_near_far() -> None:
    lo, hi = -torch.ones(3), torch.ones(3)
    o = torch.tensor([[-3.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    near, far, hit = ray_aabb(o, d, lo, hi)
    assert torch.allclose(near[:2], torch.tensor([2.0, 0.0])) and torch.allclose(far[:2], torch.tensor([4.0, 1.0]))
    assert hit.tolist() == [True, True, False] and far[2] == near[2]


def test_gravity_aligned_box_holds_a_tilted_floor() -> None:
    """A room whose SfM world is tilted 7 deg from gravity, with no point on its floor (z = 0) and furniture from
    0.25 m: the axis-aligned box's bottom face cuts the floor; the box along the cameras' up holds all of it."""
    rng = np.random.default_rng(2)
    pts = np.c_[rng.uniform(0, 6, 3000), rng.uniform(0, 5, 3000), rng.uniform(0.25, 2.4, 3000)]
    a = np.deg2rad(7.0)
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])  # truth -> SfM world
    floor = np.c_[rng.uniform(0.3, 5.7, 500), rng.uniform(0.3, 4.7, 500), np.zeros(500)] @ tilt.T
    up = tilt @ np.array([0.0, 0.0, 1.0])

    def holds(box: SceneBox) -> float:
        return float(np.all((floor > box.aabb_min) & (floor < box.aabb_max), axis=1).mean())

    assert holds(SceneBox.from_points(pts @ tilt.T)) < 0.9
    assert holds(SceneBox.from_points(pts @ tilt.T, up=up)) == 1.0
    off = SceneBox.from_points(pts @ tilt.T, up=np.array([0.0, 0.0, 1.0]), config=SceneBoxConfig(floor_margin=0.0))
    assert np.allclose(off.aabb_min, SceneBox.from_points(pts @ tilt.T).aabb_min)  # world up, no floor margin: as before
