from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from services.nerf.export import density_grid, export_density_grid, export_mesh, grid_transforms
from shared.geometry.density_grid import DensityGrid, sample_density
from services.nerf.models import NerfModel
from services.nerf.scene_box import SceneBox
from shared.errors import StageNotAvailable

BOX = SceneBox(aabb_min=(-1.0, 0.0, 2.0), aabb_max=(3.0, 2.0, 3.0))


def _grid(shape=(5, 4, 3)) -> DensityGrid:
    w2g, g2w = grid_transforms(BOX, shape)
    sigma = np.random.default_rng(0).uniform(0, 10, shape).astype(np.float32)
    return DensityGrid.create(sigma, w2g, g2w)


def _centres(grid: DensityGrid) -> tuple[np.ndarray, np.ndarray]:
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in grid.sigma.shape], indexing="ij"), -1).reshape(-1, 3)
    return idx, idx @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]


def test_sample_density_exact_at_voxel_centres() -> None:
    grid = _grid()
    idx, world = _centres(grid)
    expected = grid.sigma[idx[:, 0], idx[:, 1], idx[:, 2]]
    assert np.allclose(sample_density(grid, world), expected, atol=1e-5)
    got = sample_density(grid, torch.as_tensor(world, dtype=torch.float64))
    assert torch.allclose(got, torch.as_tensor(expected, dtype=torch.float64), atol=1e-5)


def test_sample_density_is_linear_between_centres_and_zero_outside() -> None:
    grid = _grid()
    a, b = grid.grid_to_world @ np.array([1, 2, 1, 1.0]), grid.grid_to_world @ np.array([2, 2, 1, 1.0])
    for t in (0.0, 0.3, 0.5, 1.0):
        p = (1 - t) * a[:3] + t * b[:3]
        expected = (1 - t) * grid.sigma[1, 2, 1] + t * grid.sigma[2, 2, 1]
        assert np.isclose(sample_density(grid, p[None])[0], expected, atol=1e-4)
    outside = np.array([[-5.0, 1.0, 2.5], [1.0, 1.0, 10.0]])
    assert np.all(sample_density(grid, outside) == 0)


def test_torch_sampling_matches_numpy_and_has_gradients() -> None:
    grid = _grid()
    pts = np.random.default_rng(2).uniform(BOX.aabb_min, BOX.aabb_max, (100, 3))
    t = torch.tensor(pts, requires_grad=True)
    out = sample_density(grid, t)
    assert np.allclose(out.detach().numpy(), sample_density(grid, pts), atol=1e-4)
    out.sum().backward()
    assert t.grad is not None and t.grad.abs().sum() > 0


class AnalyticModel(NerfModel):
    """σ_model(x) = 1 + x + 2y + 3z in model coordinates."""

    def __init__(self, box: SceneBox) -> None:
        super().__init__()
        self.scene_box = box
        self.dummy = nn.Parameter(torch.zeros(1))

    def static_density(self, x_model: torch.Tensor) -> torch.Tensor:
        return 1.0 + x_model @ torch.tensor([1.0, 2.0, 3.0])


def test_density_grid_axes_and_units(tmp_path) -> None:
    model = AnalyticModel(BOX)
    grid = density_grid(model, resolution=(6, 5, 4))
    assert grid.sigma.shape == (6, 5, 4) and grid.sigma.dtype == np.float32
    idx, world = _centres(grid)
    expected = model.static_density(torch.as_tensor(BOX.world_to_model(world), dtype=torch.float32)).numpy() / BOX.scale
    assert np.allclose(grid.sigma[idx[:, 0], idx[:, 1], idx[:, 2]], expected, atol=1e-5)
    assert np.allclose(grid.world_to_grid @ grid.grid_to_world, np.eye(4))
    path = export_density_grid(model, tmp_path, resolution=8)
    with np.load(path) as z:
        assert set(z.files) >= {"sigma", "world_to_grid", "grid_to_world"} and z["sigma"].shape == (8, 8, 8)
    assert DensityGrid.load(path).sigma.shape == (8, 8, 8)


def test_mesh_export_needs_scikit_image(tmp_path) -> None:
    grid = _grid((8, 8, 8))
    try:
        import skimage  # noqa: F401
    except ImportError:
        with pytest.raises(StageNotAvailable, match="scikit-image"):
            export_mesh(grid, tmp_path / "mesh.ply", level=5.0)
    else:
        path = export_mesh(grid, tmp_path / "mesh.ply", level=5.0)
        assert path.read_bytes().startswith(b"ply\n")


def test_mesh_glb_holds_the_same_surface_as_the_ply(tmp_path) -> None:
    pytest.importorskip("skimage")
    from services.sfm.ply import read_ply_points
    from tests.humans.test_glb import read_glb

    grid = _grid((8, 8, 8))
    ply = read_ply_points(export_mesh(grid, tmp_path / "mesh.ply", level=5.0))
    _, arrays = read_glb(export_mesh(grid, tmp_path / "mesh.glb", level=5.0).read_bytes())
    assert np.array_equal(arrays["POSITION"], ply.astype(np.float32))
    assert arrays["indices"].size % 3 == 0 and arrays["indices"].max() < len(ply)
    normals = arrays["NORMAL"]
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-4)


def test_the_mesh_ply_reads_back_and_other_plys_are_refused(tmp_path) -> None:
    from services.nerf.export import read_mesh_ply, write_ply
    from services.sfm.ply import point_ply_bytes
    from shared.errors import InputError

    rng = np.random.default_rng(3)
    verts = rng.normal(size=(9, 3)).astype(np.float32)
    faces = rng.integers(0, 9, (7, 3)).astype(np.int32)
    write_ply(tmp_path / "mesh.ply", verts, faces)
    back_v, back_f = read_mesh_ply(tmp_path / "mesh.ply")
    assert np.array_equal(back_v, verts) and np.array_equal(back_f, faces)
    (tmp_path / "points.ply").write_bytes(point_ply_bytes(verts.astype(float), None))
    with pytest.raises(InputError, match="not a mesh"):
        read_mesh_ply(tmp_path / "points.ply")
