from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.nerf.export import appearance_of, grid_transforms
from shared.geometry.density_grid import inside_grid
from services.nerf.inspect import (
    distance_summary,
    inside_outside_mean,
    nearest_distances,
    occupied_mask,
    render_appearance_swap,
    render_layers,
    surface_mask,
    voxel_points,
)
from services.nerf.scene_box import SceneBox
from services.nerf.trainer import build_model
from shared.geometry.density_grid import DensityGrid
from tests.nerf.nerf_testkit import SyntheticScene, dataset_of, small_trainer_config

BOX = SceneBox(aabb_min=(0.0, 0.0, 0.0), aabb_max=(2.0, 1.0, 1.0))


def _grid(sigma: np.ndarray) -> DensityGrid:
    w2g, g2w = grid_transforms(BOX, sigma.shape)  # type: ignore[arg-type]
    return DensityGrid.create(sigma, w2g, g2w)


def test_opacity_level_makes_one_voxel_that_opaque() -> None:
    grid = _grid(np.zeros((8, 4, 4), np.float32))  # voxels of 0.25 world units
    level = grid.opacity_level(0.5)
    assert level == pytest.approx(math.log(2.0) / 0.25)
    assert 1.0 - math.exp(-level * 0.25) == pytest.approx(0.5)
    with pytest.raises(ValueError):
        grid.opacity_level(1.0)


def test_occupied_and_surface_voxels_of_a_solid_block() -> None:
    sigma = np.zeros((8, 8, 8), np.float32)
    sigma[2:6, 2:6, 2:6] = 100.0  # a 4^3 block: 64 voxels, 8 of them interior
    sigma[0, 0, 0] = 1e-3  # below the level: free
    grid = _grid(sigma)
    occ = occupied_mask(grid)
    assert occ.sum() == 64
    surf = surface_mask(occ)
    assert surf.sum() == 64 - 8
    assert not surf[3:5, 3:5, 3:5].any()
    # the grid's border is no surface: a slab filling the grid's bottom has one (its top) face
    slab = np.zeros((4, 4, 4), bool)
    slab[:, :, :2] = True
    surf = surface_mask(slab)
    assert surf.sum() == 16 and surf[:, :, 1].all() and not surf[:, :, 0].any()
    assert not surface_mask(np.ones((3, 3, 3), bool)).any()


def test_voxel_points_inside_grid_and_distances() -> None:
    sigma = np.zeros((8, 4, 4), np.float32)
    grid = _grid(sigma)
    mask = np.zeros_like(sigma, bool)
    mask[0, 0, 0] = mask[7, 3, 3] = True
    pts = voxel_points(grid, mask)
    assert np.allclose(pts, [[0.125, 0.125, 0.125], [1.875, 0.875, 0.875]])
    assert inside_grid(grid, np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 1.0], [2.01, 0.5, 0.5]])).tolist() == [
        True, True, False]
    d = nearest_distances(np.array([[0.125, 0.125, 0.625], [1.875, 0.875, 0.875]]), pts)
    assert np.allclose(d, [0.5, 0.0])
    assert np.all(np.isinf(nearest_distances(pts, np.zeros((0, 3)))))
    s = distance_summary(np.array([0.0, 1.0, 2.0, 3.0]), thresholds=(1.0,))
    assert s["median"] == 1.5 and s["within_1"] == 0.5 and s["count"] == 4
    empty = distance_summary(np.zeros(0), thresholds=(1.0,))
    assert empty["count"] == 0 and math.isnan(empty["median"]) and math.isnan(empty["within_1"])


def test_inside_outside_mean() -> None:
    values = np.array([[1.0, 2.0], [3.0, 4.0]])
    mask = np.array([[True, False], [False, False]])
    assert inside_outside_mean(values, mask) == (1.0, 3.0)
    inside, outside = inside_outside_mean(values, np.zeros((2, 2), bool))
    assert math.isnan(inside) and outside == 2.5


def _set_transient_head(model, density_bias: float, rgb_bias: tuple[float, float, float]) -> None:
    """Make the transient field the same everywhere: σ_τ = softplus(density_bias - 2), c_τ = sigmoid(rgb_bias),
    β_τ = softplus(0)."""
    last = model.field.transient.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias[0] = density_bias
        last.bias[1:4] = torch.tensor(rgb_bias)
        last.bias[4] = 0.0


def test_render_layers_exposes_static_transient_and_beta(scene: SyntheticScene, scene_box: SceneBox) -> None:
    data = dataset_of(scene, scene.train_names[:3], scene_box)
    cfg = small_trainer_config()
    model = build_model(cfg.model, data.num_images, scene_box)
    model.train_step.fill_(cfg.model.transient_start_step)  # transient field switched on
    with torch.no_grad():  # a visible appearance difference between images 0 and 1
        model.field.appearance.weight[0].fill_(-3.0)
        model.field.appearance.weight[1].fill_(3.0)
    h, w = data.sizes[0]
    static_only = render_layers(model, data, 0, with_transient=False)
    assert static_only.beta is None and static_only.transient_alpha is None and static_only.transient_rgb is None

    # an opaque red transient in front of everything: the composite is the transient, the static layer unchanged
    _set_transient_head(model, 60.0, (12.0, -12.0, -12.0))
    opaque = render_layers(model, data, 0)
    assert opaque.rgb.shape == (h, w, 3) and opaque.transient_alpha.shape == (h, w)
    hit = opaque.transient_alpha > 0.5  # rays with samples in the box; the others see the background only
    assert hit.mean() > 0.5 and np.median(opaque.transient_alpha[hit]) > 0.98
    assert np.allclose(opaque.transient_rgb, opaque.transient_alpha[..., None] * [1.0, 0.0, 0.0], atol=1e-4)
    assert np.abs(opaque.rgb[hit] - [1.0, 0.0, 0.0]).mean() < 0.05
    assert np.allclose(opaque.rgb[~hit], static_only.rgb_static[~hit], atol=1e-5)
    assert np.allclose(opaque.rgb_static, static_only.rgb_static, atol=1e-5)
    # β = beta_min + Σ w_τ β_τ, here with β_τ = softplus(0) at every sample; c_τ likewise
    assert np.allclose(opaque.beta, cfg.model.field.beta_min + opaque.transient_alpha * math.log(2.0), atol=1e-4)

    # an empty transient: the composite is the static render
    _set_transient_head(model, -60.0, (12.0, -12.0, -12.0))
    empty = render_layers(model, data, 0)
    assert np.allclose(empty.transient_alpha, 0.0, atol=1e-6)
    assert np.allclose(empty.rgb, static_only.rgb_static, atol=1e-5)
    assert np.allclose(empty.beta, cfg.model.field.beta_min, atol=1e-6)

    own = appearance_of(model, 0)
    assert torch.equal(own, model.field.appearance.weight[0])
    assert torch.allclose(appearance_of(model, None), model.field.appearance.weight.mean(0))
    assert np.allclose(render_layers(model, data, 0, appearance=own).rgb_static, static_only.rgb_static, atol=1e-5)
    swapped = render_appearance_swap(model, data, 0, [0, 1])
    assert len(swapped) == 2 and np.abs(swapped[0] - swapped[1]).mean() > 1e-3
    assert np.allclose(swapped[0], static_only.rgb_static, atol=1e-5)
