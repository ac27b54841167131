"""Looking inside a trained NeRF-W: per-image layers (static, transient, β), appearance swaps, and the
geometry of its density grid (occupied set, surface voxels, distances to reference points).

Opacity threshold of the occupied set: a voxel is occupied when one voxel length of its density is at
least `opacity` opaque, 1 - exp(-σ · L) ≥ opacity, i.e. σ ≥ -ln(1 - opacity) / L with L the grid's
smallest voxel side (world units); opacity 0.5 gives ln 2 / L, the level `export_mesh` meshes at.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from services.nerf.data import RayDataset
from services.nerf.export import appearance_of
from services.nerf.models import NerfModel, evaluating
from services.nerf.renderer import render_chunked
from shared.geometry.density_grid import DensityGrid


@dataclass
class ImageLayers:
    """One image rendered by a NeRF-W, every layer [H, W] or [H, W, 3] float32 (colours in [0, 1])."""

    rgb: np.ndarray  # static + transient (the training render); equals rgb_static without transients
    rgb_static: np.ndarray  # the static scene alone (test-time render)
    depth: np.ndarray  # expected static depth along the ray, world units
    accumulation_static: np.ndarray  # static opacity
    transient_rgb: np.ndarray | None = None  # Σ T α^τ c^τ (premultiplied by the transient opacity)
    transient_alpha: np.ndarray | None = None  # Σ T α^τ, the transient opacity
    beta: np.ndarray | None = None  # per-ray uncertainty β (β_min where nothing transient is seen)


@torch.no_grad()
def render_layers(
    model: NerfModel,
    data: RayDataset,
    index: int,
    appearance: torch.Tensor | None = None,
    with_transient: bool = True,
    chunk: int = 8192,
) -> ImageLayers:
    """Render image `index` of `data`. With `appearance=None` the image's own embeddings are used (and its
    transient code, when `with_transient` and the model's transient field is on); a given `appearance`
    ([A]) replaces the appearance embedding and renders the static scene only."""
    h, w = data.sizes[index]
    device = next(model.parameters()).device
    rays = data.image_rays(index).to(device)  # the caller's dataset stays where it is
    app = None if appearance is None else appearance.to(device)
    with evaluating(model):
        out = render_chunked(
            lambda sl: model(rays.slice(sl), appearance=app, with_transient=with_transient), len(rays), chunk
        )

    def img(t: torch.Tensor | None, channels: int = 1) -> np.ndarray | None:
        if t is None:
            return None
        shape = (h, w) if channels == 1 else (h, w, channels)
        return t.float().reshape(shape).cpu().numpy()

    rgb_static = img(out.rgb_static.clamp(0, 1), 3)
    assert rgb_static is not None
    return ImageLayers(
        rgb=img(out.rgb.clamp(0, 1), 3),  # type: ignore[arg-type]
        rgb_static=rgb_static,
        depth=img(out.depth * model.scene_box.scale),  # type: ignore[arg-type]
        accumulation_static=img(out.accumulation_static),  # type: ignore[arg-type]
        transient_rgb=img(None if out.transient_rgb is None else out.transient_rgb.clamp(0, 1), 3),
        transient_alpha=img(out.transient_alpha),
        beta=img(out.beta),
    )


def render_appearance_swap(
    model: NerfModel, data: RayDataset, index: int, donors: list[int], chunk: int = 8192
) -> list[np.ndarray]:
    """Static renders of image `index` under the appearance embedding of each image in `donors`."""
    return [render_layers(model, data, index, appearance_of(model, d), False, chunk).rgb_static for d in donors]


def inside_outside_mean(values: np.ndarray, mask: np.ndarray) -> tuple[float, float]:
    """Mean of `values` where `mask` is True and where it is False (NaN for an empty side)."""
    m = np.asarray(mask, dtype=bool)
    v = np.asarray(values, dtype=np.float64)
    inside = float(v[m].mean()) if m.any() else float("nan")
    outside = float(v[~m].mean()) if (~m).any() else float("nan")
    return inside, outside


def occupied_mask(grid: DensityGrid, opacity: float = 0.5) -> np.ndarray:
    """[X, Y, Z] bool: voxels whose density reaches `DensityGrid.opacity_level`."""
    return grid.sigma >= grid.opacity_level(opacity)


def surface_mask(occupied: np.ndarray) -> np.ndarray:
    """Occupied voxels with at least one free 6-neighbour inside the grid. Beyond the grid's border nothing is
    known, so a border voxel's missing neighbour counts as the voxel itself: a wall cut by the border gets
    no surface there."""
    occ = np.asarray(occupied, dtype=bool)
    padded = np.pad(occ, 1, mode="edge")
    interior = np.ones_like(occ)
    for axis in range(3):
        for shift in (-1, 1):
            interior &= np.roll(padded, shift, axis=axis)[1:-1, 1:-1, 1:-1]
    return occ & ~interior


def voxel_points(grid: DensityGrid, mask: np.ndarray) -> np.ndarray:
    """World coordinates [N, 3] of the centres of the voxels selected by `mask`."""
    return grid.index_to_world(np.argwhere(mask))


def nearest_distances(queries: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Euclidean distance from each query point [N, 3] to its nearest reference point [M, 3]."""
    q = np.asarray(queries, dtype=np.float64).reshape(-1, 3)
    ref = np.asarray(reference, dtype=np.float64).reshape(-1, 3)
    if len(ref) == 0:
        return np.full(len(q), np.inf)
    if len(q) == 0:
        return np.zeros(0)
    return cKDTree(ref).query(q)[0]


def distance_summary(distances: np.ndarray, thresholds: tuple[float, ...] = ()) -> dict[str, float]:
    """Median, 90th percentile, mean and the share below each threshold of a set of distances."""
    d = np.asarray(distances, dtype=np.float64)
    if len(d) == 0:  # nothing to measure: every statistic is undefined
        return {"count": 0, "median": math.nan, "p90": math.nan, "mean": math.nan,
                **{f"within_{t:g}": math.nan for t in thresholds}}
    out = {"count": int(len(d)), "median": float(np.median(d)), "p90": float(np.percentile(d, 90)),
           "mean": float(d.mean())}
    for t in thresholds:
        out[f"within_{t:g}"] = float((d <= t).mean())
    return out
