"""Exports of a trained model: the static density grid (occupancy proxy for body fitting), views, a mesh.

`density_grid.npz`:
    sigma          float32 [X, Y, Z], static density at voxel centres, per WORLD unit of length,
                   indexed sigma[i, j, k] with i along world x, j along world y, k along world z
    world_to_grid  4x4: world point -> continuous voxel index (i, j, k); voxel centres are integers
    grid_to_world  4x4: its inverse
(the file format and its sampler live in shared/geometry/density_grid.py)
The opacity of a segment of length L (world units) through density σ is 1 - exp(-σ L).
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import torch

from services.nerf.data import RayDataset
from services.nerf.models import NerfModel
from services.nerf.renderer import render_chunked
from services.nerf.scene_box import SceneBox
from shared.geometry.density_grid import DensityGrid
from shared.errors import InputError, StageNotAvailable

DENSITY_GRID_FILE = "density_grid.npz"


def grid_transforms(box: SceneBox, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """world_to_grid and grid_to_world for voxels tiling `box`; voxel (i,j,k)'s centre is an integer index."""
    lo = np.asarray(box.aabb_min)
    vs = (np.asarray(box.aabb_max) - lo) / np.asarray(shape)
    g2w = np.eye(4)
    g2w[:3, :3] = np.diag(vs)
    g2w[:3, 3] = lo + 0.5 * vs
    return np.linalg.inv(g2w), g2w


@torch.no_grad()
def density_grid(model: NerfModel, resolution: int | tuple[int, int, int] = 128, chunk: int = 1 << 16) -> DensityGrid:
    """Static σ of the model at voxel centres over its scene box, in world units."""
    shape = (resolution,) * 3 if isinstance(resolution, int) else tuple(resolution)
    if min(shape) < 2:
        raise InputError("density grid resolution must be at least 2")
    box = model.scene_box
    w2g, g2w = grid_transforms(box, shape)  # type: ignore[arg-type]
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).reshape(-1, 3)
    world = idx @ g2w[:3, :3].T + g2w[:3, 3]
    device = next(model.parameters()).device
    pts = torch.as_tensor(box.world_to_model(world), dtype=torch.float32, device=device)
    was_training = model.training
    model.eval()
    sigma = torch.cat([model.static_density(c) for c in pts.split(chunk)]).float().cpu().numpy()
    model.train(was_training)
    # σ is per model unit; a world length is `scale` model lengths shorter.
    sigma = (sigma / box.scale).reshape(shape).astype(np.float32)
    return DensityGrid.create(sigma, w2g, g2w)


def export_density_grid(model: NerfModel, out_dir: Path, resolution: int = 128) -> Path:
    path = Path(out_dir) / DENSITY_GRID_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    density_grid(model, resolution).save(path)
    return path


def render_views(
    model: NerfModel,
    data: RayDataset,
    out_dir: Path,
    appearance: dict[str, torch.Tensor] | None = None,
    chunk: int = 8192,
    depth_png_scale: float = 1000.0,
) -> list[Path]:
    """Static RGB PNG, 16-bit z-depth PNG (world units × `depth_png_scale`) and float depth .npy per image."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    was_training = model.training
    model.eval()
    written = []
    for i, name in enumerate(data.names):
        h, w = data.sizes[i]
        rays = data.image_rays(i)
        app = (appearance or {}).get(name, model.mean_appearance())
        out = render_chunked(lambda sl: model(rays.slice(sl), appearance=app, with_transient=False), len(rays), chunk)
        rgb = (out.rgb_static.clamp(0, 1).view(h, w, 3).cpu().numpy() * 255 + 0.5).astype(np.uint8)
        cam_z = data.c2w[i, :3, 2].to(rays.dirs.device)
        zdepth = (out.depth * (rays.dirs @ cam_z) * model.scene_box.scale).view(h, w).cpu().numpy()
        zdepth = np.where(out.accumulation_static.view(h, w).cpu().numpy() > 0.5, zdepth, 0.0)
        stem = Path(name).stem
        cv2.imwrite(str(out_dir / f"{stem}_rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out_dir / f"{stem}_depth.png"), np.clip(zdepth * depth_png_scale, 0, 65535).astype(np.uint16))
        np.save(out_dir / f"{stem}_depth.npy", zdepth.astype(np.float32))
        written += [out_dir / f"{stem}_rgb.png", out_dir / f"{stem}_depth.png"]
    model.train(was_training)
    return written


def export_mesh(grid: DensityGrid, path: Path, level: float | None = None) -> Path:
    """Marching-cubes surface of the density grid as a binary PLY (world units). Needs scikit-image.

    `level` defaults to the density at which one voxel of material is 50 % opaque.
    """
    try:
        from skimage.measure import marching_cubes  # type: ignore[import-not-found]
    except ImportError as exc:
        raise StageNotAvailable(
            "mesh export needs scikit-image (pip install scikit-image); the density grid export works without it"
        ) from exc
    if level is None:
        level = math.log(2.0) / float(np.min(grid.voxel_size))
    if not (grid.sigma.min() < level < grid.sigma.max()):
        raise InputError(f"mesh level {level:.3g} is outside the density range of the grid: nothing to mesh")
    verts, faces, _, _ = marching_cubes(grid.sigma, level=level)
    world = verts @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]
    write_ply(Path(path), world.astype(np.float32), faces.astype(np.int32))
    return Path(path)


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    face_rec = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_rec["n"] = 3
    face_rec["idx"] = faces
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        fh.write(vertices.astype("<f4").tobytes())
        fh.write(face_rec.tobytes())
