"""Support surfaces: where a standing or sitting person's feet (or seat) can rest — the floor and the tops
of furniture — and gravity's up direction. They pin a monocular body's depth (the ground-contact term
`terms.Support` and the initial depth along the body's ray in init.py).

Sources, one function each:
* `from_density`: the NeRF density grid (the tops of occupied matter: the floor is the largest top,
  furniture tops the others), gravity from the cameras;
* `from_points`: a point set (the SfM points where there is no NeRF, or a floor a user supplies): a
  robust floor plane perpendicular to gravity (the cameras' mean up, refined by the plane's normal).

The density grid also says which seen feet can be evidence of a contact: a foot whose floor point the set's
matter hides from the camera (a sofa-sitter's feet behind the coffee table) is a detector's guess, not a
foot seen standing there (`hidden`).

A surface is a height along `up`. Heights of the raised tops are kept in a map over the horizontal
plane (cells of `cell_m`); everywhere else the floor holds. `below(points)` is the highest support at
or below each point (a `tolerance_m` above counts, so a foot sunk a little into a seat still rests on it).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
import torch

from services.humans import skeleton
from services.humans.cameras import Camera
from services.humans.fit.config import SupportConfig
from shared.errors import InputError
from shared.geometry.conventions import (
    c2w_from_cam_from_world,
    camera_up,
    floor_axes,
    level_camera_up,
)
from shared.geometry.density_grid import DensityGrid, ray_termination_depth, trilinear

SEAT_HEIGHTS_M = (0.25, 0.8)  # what can be a seat: a raised top this high above the floor (chairs, sofas, stools)

def c2ws(cameras: Sequence[Camera]) -> np.ndarray:
    """The cameras' OpenCV camera-to-world matrices [N, 4, 4] (shared.geometry.conventions' form)."""
    return np.array([c2w_from_cam_from_world(np.c_[c.R, c.t]) for c in cameras]).reshape(-1, 4, 4)


def cameras_up(cameras: Sequence[Camera], level: bool = True) -> np.ndarray:
    """Gravity's up in world coordinates from the cameras (`conventions.camera_up`: with `level`, perpendicular to
    every level camera's right axis where their directions differ; without, their mean image up)."""
    if not cameras:
        raise InputError("the up direction needs at least one camera")
    try:
        return camera_up(c2ws(cameras), level)
    except ValueError as exc:
        raise InputError(str(exc)) from exc


def _basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two horizontal unit axes perpendicular to `up`: the analytics' floor axes turned by -90 deg about up (the
    support grid's layout since it was written)."""
    e1, e2 = floor_axes(up)
    return e2, -e1


@dataclasses.dataclass(frozen=True)
class SupportSurfaces:
    up: np.ndarray  # [3] unit, world
    floor: float  # the floor's height along `up`
    tolerance_m: float = 0.1
    # Raised tops (furniture): heights [X,Y,K] (NaN: none) over cells of `cell_m` from `origin` along (e1, e2).
    tops: np.ndarray | None = None
    origin: np.ndarray | None = None  # [2]
    cell_m: float = 0.1
    source: str = "points"
    # The set's matter (metric density grid) that can hide a contact point from the camera; None: nothing hides.
    matter: DensityGrid | None = None
    hide_opacity: float = 0.5
    hide_margin_m: float = 0.15
    hide_samples: int = 48

    def below(self, points: np.ndarray) -> np.ndarray:
        """The support height under each world point [...,3] -> [...]: the highest top at most
        `tolerance_m` above the point in its cell, else the floor."""
        pts = np.asarray(points, dtype=np.float64)
        out = np.full(pts.shape[:-1], self.floor)
        if self.tops is None or self.origin is None:
            return out
        e1, e2 = _basis(self.up)
        h = pts @ self.up
        ij = np.floor((np.stack([pts @ e1, pts @ e2], -1) - self.origin) / self.cell_m).astype(int)
        X, Y, _ = self.tops.shape
        inside = (ij[..., 0] >= 0) & (ij[..., 0] < X) & (ij[..., 1] >= 0) & (ij[..., 1] < Y)
        cell = self.tops[np.clip(ij[..., 0], 0, X - 1), np.clip(ij[..., 1], 0, Y - 1)]  # [...,K]
        usable = inside[..., None] & np.isfinite(cell) & (cell <= h[..., None] + self.tolerance_m)
        best = np.where(usable, cell, -np.inf).max(-1)
        return np.maximum(out, best)

    def gap(self, points: np.ndarray) -> np.ndarray:
        """Height of each world point above its support [...] (negative: below it)."""
        pts = np.asarray(points, dtype=np.float64)
        return pts @ self.up - self.below(pts)

    def seat_point(self, centre: np.ndarray, direction: np.ndarray, clearance: float,
                   heights: tuple[float, float] = SEAT_HEIGHTS_M, step_m: float = 0.01, max_m: float = 20.0
                   ) -> np.ndarray | None:
        """Where a sitter's hips seen along the ray `centre + lam * direction` rest `clearance` above a seat (a
        raised top `heights` above the floor): the first point of the ray at or under that height over a seat,
        or None (no raised tops, or the ray meets none)."""
        if self.tops is None:
            return None
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        lam = np.arange(step_m, max_m, step_m)
        pts = np.asarray(centre, float) + lam[:, None] * d
        under = self.below(pts)
        raise_m = under - self.floor
        seat = (raise_m >= heights[0]) & (raise_m <= heights[1])
        hit = np.flatnonzero(seat & (pts @ self.up - under <= clearance))
        return None if not len(hit) else pts[hit[0]]

    def seat_under(self, points: np.ndarray, heights: tuple[float, float] = SEAT_HEIGHTS_M) -> np.ndarray:
        """Whether the support under each world point [...,3] (`below`) is a seat -> [...] bool: a raised top
        `heights` above the floor (as `seat_point` has it)."""
        raise_m = self.below(points) - self.floor
        return (raise_m >= heights[0]) & (raise_m <= heights[1])

    def hidden(self, centre: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Whether the set's matter hides each world point [N,3] from a camera at `centre` [3] -> [N] bool: the
        opacity accumulated along the sight line, stopped `hide_margin_m` short of the point (a NeRF's floor is
        a fuzzy layer there), exceeds `hide_opacity`. All False without `matter`."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.matter is None or not len(pts):
            return np.zeros(len(pts), bool)
        c = np.asarray(centre, dtype=np.float64)
        length = np.linalg.norm(pts - c, axis=1)
        reach = np.clip(length - self.hide_margin_m, 0.0, None)  # [N]
        t = (np.arange(self.hide_samples) + 0.5) / self.hide_samples  # [S]
        dirs = (pts - c) / np.maximum(length, 1e-9)[:, None]
        samples = c + (reach[:, None, None] * t[None, :, None]) * dirs[:, None]  # [N,S,3]
        g = self.matter
        idx = samples @ g.world_to_grid[:3, :3].T + g.world_to_grid[:3, 3]
        sigma = trilinear(torch.as_tensor(np.maximum(g.sigma, 0.0), dtype=torch.float64), torch.as_tensor(idx)).numpy()
        alpha = 1.0 - np.exp(-sigma.sum(1) * reach / self.hide_samples)
        return alpha > self.hide_opacity


def floor_plane(points: np.ndarray, up: np.ndarray, config: SupportConfig, below: float | None = None
                ) -> tuple[np.ndarray, float] | None:
    """The floor in a point set [N,3]: RANSAC over planes whose normal is within `max_tilt_deg` of `up`
    (the cameras' mean up tilts with their pitch) and whose height is under `below` (the cameras stand
    above the floor: this drops a ceiling); the plane with the most points within `floor_bin_m`, holding
    at least `floor_min_fraction` of them, refined by least squares. (normal, height along it) or None."""
    pts = np.asarray(points, float)
    if len(pts) < config.min_points:
        return None
    rng = np.random.default_rng(0)
    cos_tilt = np.cos(np.deg2rad(config.max_tilt_deg))
    best, best_count = None, int(np.ceil(config.floor_min_fraction * len(pts)))
    for _ in range(config.ransac_iters):
        a, b, c = pts[rng.choice(len(pts), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm if n @ up > 0 else -n / norm
        if n @ up < cos_tilt:
            continue
        h = float(n @ a)
        count = int((np.abs(pts @ n - h) < config.floor_bin_m).sum())
        if (below is None or h < below) and count >= best_count:
            best, best_count = (n, h), count
    if best is None:
        return None
    inliers = pts[np.abs(pts @ best[0] - best[1]) < config.floor_bin_m]
    normal = np.linalg.svd(inliers - inliers.mean(0), full_matrices=False)[2][-1]
    normal = normal if normal @ best[0] > 0 else -normal
    return normal, float(np.median(inliers @ normal))


def from_points(points: np.ndarray, up: np.ndarray, config: SupportConfig | None = None,
                cameras: Sequence[Camera] = ()) -> SupportSurfaces | None:
    """A floor from a point set [N,3] (world), gravity near `up`, under every camera given; None when
    no floor plane is found."""
    cfg = config or SupportConfig()
    pts = np.asarray(points, float).reshape(-1, 3)
    pts = pts[np.isfinite(pts).all(-1)]
    up = np.asarray(up, float) / np.linalg.norm(up)
    below = min(float(c.center @ up) for c in cameras) if cameras else None
    plane = floor_plane(pts, up, cfg, below)
    if plane is None:
        return None
    return SupportSurfaces(plane[0], plane[1], cfg.tolerance_m, source="points")


def _tops(grid: DensityGrid, solid: np.ndarray, up: np.ndarray, cfg: SupportConfig
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """World points topping matter (at least `clearance_m` free above them along `up`), their heights,
    their horizontal cells and the cells' origin."""
    world = solid @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]
    e1, e2 = _basis(up)
    uv = np.stack([world @ e1, world @ e2], -1)
    origin = uv.min(0)
    ij = np.floor((uv - origin) / cfg.cell_m).astype(int)
    h = world @ up
    order = np.lexsort((h, ij[:, 1], ij[:, 0]))
    world, ij, h = world[order], ij[order], h[order]
    same_cell = np.r_[(ij[1:] == ij[:-1]).all(-1), False]
    gap_above = np.where(same_cell, np.r_[h[1:] - h[:-1], np.inf], np.inf)
    top = gap_above >= cfg.clearance_m
    # a voxel centre sits half a voxel below the surface it tops
    half = 0.5 * float(np.abs(grid.grid_to_world[:3, :3].T @ up).max())
    return world[top] + half * up, h[top] + half, ij[top], origin


def _ray_tops(grid: DensityGrid, up: np.ndarray, cfg: SupportConfig, start: float | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """As `_tops`, from rays cast straight down: one per voxel-spaced point of the grid's horizontal footprint, from
    height `start` along `up` (None: the grid's top), each ending where its accumulated opacity reaches
    `occupied_opacity`; a top has `clearance_m` of free space above it (a ray stopped sooner is a wall's). Unlike a
    voxel's own opacity this holds for any density scale: a depth-supervised NeRF's sharp, thin surfaces reach an
    opaque step in few voxels (default demo: 16 voxels, against 6,339 without the depth loss), yet stop rays."""
    corners = grid.corners_world()
    e1, e2 = _basis(up)
    uv = np.stack([corners @ e1, corners @ e2], -1)
    h = corners @ up
    top = float(h.max()) if start is None else min(float(start), float(h.max()))
    step = float(np.min(grid.voxel_size))
    a, b = (np.arange(lo, hi + step / 2, step) for lo, hi in zip(uv.min(0), uv.max(0)))
    ga, gb = (x.reshape(-1) for x in np.meshgrid(a, b, indexing="ij"))
    origins = ga[:, None] * e1 + gb[:, None] * e2 + top * up
    depth = ray_termination_depth(grid, origins, np.repeat(-up[None], len(origins), 0),
                                  np.full(len(origins), top - float(h.min())), cfg.occupied_opacity)
    keep = np.isfinite(depth) & (depth >= cfg.clearance_m)
    world = origins[keep] - depth[keep, None] * up
    pts_uv = np.stack([world @ e1, world @ e2], -1)
    origin = pts_uv.min(0) if len(pts_uv) else np.zeros(2)
    ij = np.floor((pts_uv - origin) / cfg.cell_m).astype(int)
    return world, world @ up, ij, origin


def _level_floor(tops: np.ndarray, up: np.ndarray, cfg: SupportConfig, voxel_m: float, below: float | None
                 ) -> tuple[float, float] | None:
    """The floor's height along a trusted gravity `up` from the tops [N,3] of the grid's matter, and the top of its
    fog slab (-inf: none): the band of two voxels (at least `floor_bin_m`) under the cameras holding the most tops (at
    least `floor_min_fraction`), and its `floor_quantile`: fog over a floor (a NeRF's, where few views constrain it)
    can only add matter above it, so the floor is the band's lower envelope. With `floor_slab_fraction` the band is
    the lowest one dense enough instead: fog can thicken the floor into a slab whose densest band lies well above
    it (seed-11 demo, a depth-supervised grid: 40 cm); the slab goes up while its bands hold that fraction of the
    count a band needs to be dense (at least 2 tops), and tops inside it are the fog's, no seats. None: no band."""
    h = tops @ up
    keep = np.ones(len(h), bool) if below is None else h < below
    if keep.sum() < cfg.min_points:
        return None
    band = max(2.0 * voxel_m, cfg.floor_bin_m)
    hs = np.sort(h[keep])
    counts = np.searchsorted(hs, hs + band) - np.arange(len(hs))  # tops in [h, h + band)
    need = np.ceil(cfg.floor_min_fraction * len(h))
    dense = np.flatnonzero(counts >= need)
    if not len(dense):
        return None
    best = int(dense[0]) if cfg.floor_slab_fraction is not None else int(counts.argmax())
    layer = hs[(hs >= hs[best] - voxel_m) & (hs < hs[best] + band)]
    slab_top = -np.inf
    if cfg.floor_slab_fraction is not None:
        # a bar of at least 2 tops: every top counts itself, so a bar of 1 would find no thin band on a small grid
        thin = np.flatnonzero(counts[best:] < max(cfg.floor_slab_fraction * need, 2.0))
        slab_top = float(hs[best + thin[0]]) if len(thin) else -np.inf  # no thin band: no slab told apart
    return float(np.quantile(layer, cfg.floor_quantile)), slab_top


def from_density(grid: DensityGrid, up: np.ndarray, config: SupportConfig | None = None,
                 cameras: Sequence[Camera] = ()) -> SupportSurfaces | None:
    """Floor and furniture tops from the density grid: a voxel is matter where one `step_m` step is
    opaque beyond `occupied_opacity`; a top is matter with at least `clearance_m` of free space above
    it. With level cameras (`conventions.level_camera_up`) gravity is the floor's normal and its height the densest
    layer of tops under the cameras (with `floor_slab_fraction`: the lowest dense one; `_level_floor`): a plane
    fitted to a fuzzy voxel layer tilts (generated episode: 7 deg, the floor 40 cm high where people stand). Else the floor is the plane through most tops (`floor_plane`, under
    the cameras). The tops higher than `min_raise_m` above it (and above the level floor's fog slab) are raised
    supports, kept per horizontal cell."""
    cfg = config or SupportConfig()
    up = np.asarray(up, float) / np.linalg.norm(up)
    level = level_camera_up(c2ws(cameras)) if cfg.level_floor else None
    if cfg.tops == "rays":
        lowest = lambda u: min(float(c.center @ u) for c in cameras) if cameras else None
        tops_of = lambda u: _ray_tops(grid, u, cfg, lowest(u))
    else:
        opacity = 1.0 - np.exp(-np.maximum(grid.sigma.astype(np.float64), 0.0) * cfg.step_m)
        solid = np.argwhere(opacity > cfg.occupied_opacity).astype(float)
        if len(solid) < cfg.min_points:
            return None
        tops_of = lambda u: _tops(grid, solid, u, cfg)
    if level is not None:
        below = min(float(c.center @ level) for c in cameras)
        voxel = float(np.abs(grid.grid_to_world[:3, :3].T @ level).max())
        level_tops = tops_of(level)
        found = _level_floor(level_tops[0], level, cfg, voxel, below)
        floor = None if found is None else SupportSurfaces(level, found[0], cfg.tolerance_m, source="points")
        slab_top = -np.inf if found is None else found[1]
    else:
        floor, slab_top = from_points(tops_of(up)[0], up, cfg, cameras), -np.inf
    if floor is None:
        return None
    # the level floor's up is gravity's (its tops are those already found); a fitted plane's is its own normal
    _, top_h, top_ij, origin = level_tops if level is not None else tops_of(floor.up)
    raised = top_h > max(floor.floor + cfg.min_raise_m, slab_top)
    hide = {"matter": grid, "hide_opacity": cfg.hide_opacity, "hide_margin_m": cfg.hide_margin_m} if cfg.hide_feet else {}
    if not raised.any():
        return dataclasses.replace(floor, source="density_grid", **hide)
    X, Y = top_ij.max(0) + 1
    tops = np.full((X, Y, cfg.max_tops_per_cell), np.nan)
    fill = np.zeros((X, Y), int)
    for (i, j), t in zip(top_ij[raised], top_h[raised]):
        if fill[i, j] < cfg.max_tops_per_cell:
            tops[i, j, fill[i, j]] = t
            fill[i, j] += 1
    return dataclasses.replace(floor, tops=tops, origin=origin, cell_m=cfg.cell_m, source="density_grid", **hide)


def from_people(joints: np.ndarray, up: np.ndarray, clearance: float, config: SupportConfig | None = None
                ) -> SupportSurfaces | None:
    """A floor under people placed from several views (multi-shot fits, world joints [N,23,3]), for a set whose
    grid and points give none: standing or sitting, a person's lowest joint (a foot's) rests `clearance` above it;
    the median over them, at least `config.people_floor_min` of them. None: too few."""
    cfg = config or SupportConfig()
    pts = np.asarray(joints, float).reshape(-1, skeleton.NUM_JOINTS, 3)
    if cfg.people_floor_min is None or len(pts) < cfg.people_floor_min:
        return None
    up = np.asarray(up, float) / np.linalg.norm(up)
    lowest = (pts @ up).min(1)
    return SupportSurfaces(up, float(np.median(lowest)) - clearance, cfg.tolerance_m, source="people")


def floor_checked(surfaces: SupportSurfaces, people: SupportSurfaces | None, max_gap_m: float) -> SupportSurfaces:
    """The density grid's surfaces with the people's floor (`from_people`) where the grid's lies more than `max_gap_m`
    from it; the raised tops stay those the grid's floor chose (a fog slab's tops are no seats)."""
    if people is None or surfaces.source != "density_grid" or abs(surfaces.floor - people.floor) <= max_gap_m:
        return surfaces
    return dataclasses.replace(surfaces, floor=people.floor)


def with_seats(surfaces: SupportSurfaces, hips: np.ndarray, clearance: float, radius_m: float) -> SupportSurfaces:
    """The surfaces with a seat under each sitter's hips (world [N,3], placed from several views: a multi-shot
    fit): a raised top `clearance` below them over the cells within `radius_m` of them. A seat the NeRF missed,
    or hid under its sitter, is then one the sitter's monocular frames can rest on (`seat_point`)."""
    pts = np.asarray(hips, float).reshape(-1, 3)
    if not len(pts):
        return surfaces
    e1, e2 = _basis(surfaces.up)
    uv = np.stack([pts @ e1, pts @ e2], -1)
    cell = surfaces.cell_m
    reach = int(np.ceil(radius_m / cell))
    old = surfaces.tops if surfaces.tops is not None else np.full((0, 0, 1), np.nan)
    origin = surfaces.origin if surfaces.origin is not None else uv.min(0)
    lo = np.minimum(origin, np.floor((uv.min(0) - origin) / cell - reach) * cell + origin)
    shift = np.round((origin - lo) / cell).astype(int)
    hi = np.floor((uv.max(0) - lo) / cell).astype(int) + reach + 1
    size = np.maximum(hi, shift + old.shape[:2])
    tops = np.full((size[0], size[1], old.shape[2] + 1), np.nan)
    tops[shift[0]:shift[0] + old.shape[0], shift[1]:shift[1] + old.shape[1], :old.shape[2]] = old
    ci, cj = np.meshgrid(np.arange(size[0]), np.arange(size[1]), indexing="ij")
    centres = lo + (np.stack([ci, cj], -1) + 0.5) * cell  # [X,Y,2]
    for p, q in zip(pts, uv):
        near = np.linalg.norm(centres - q, axis=-1) <= radius_m
        seat = float(p @ surfaces.up) - clearance
        tops[..., -1] = np.where(near, np.fmax(tops[..., -1], seat), tops[..., -1])
    return dataclasses.replace(surfaces, tops=tops, origin=lo)
