"""The set's depth behind a removed person where the NeRF has none (outside its scene box, or where it learnt
nothing): the set around a person is mostly planes (floor, walls), so planes are fitted robustly to the 3D
points seen in the window around the hole (the SfM points, and the NeRF's own surface points there) and each
pixel without a NeRF surface takes the plane whose points are nearest to it in the image. With a depth there,
other frames' pixels of the set can be warped into the hole as elsewhere."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.editing.layers import Window
from shared.synthetic.render import PinholeCamera

NEAR = 0.05
MAX_NERF_POINTS = 2000  # the NeRF's surface points in the window are subsampled to this many


@dataclass(frozen=True)
class Plane:
    normal: np.ndarray  # [3] unit, world
    offset: float  # points x on the plane: normal @ x == offset
    uv: np.ndarray  # [M, 2] its inlier points in the window's image (pixels, window coordinates)


def window_rays(camera: PinholeCamera, window: Window) -> np.ndarray:
    """[h, w, 3] world directions of the window's pixel centres, scaled so their camera z is 1."""
    x0, y0, x1, y1 = window
    v, u = np.mgrid[y0:y1, x0:x1] + 0.5
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(camera.K).T
    return rays @ camera.camtoworld[:3, :3].T


def fit_planes(points: np.ndarray, uv: np.ndarray, z: np.ndarray, inlier: float, max_planes: int, min_points: int,
               tries: int, seed: int = 0) -> list[Plane]:
    """Up to `max_planes` planes through the `points` [N, 3] (world), RANSAC one after the other on what the
    earlier ones left; a point lies on a plane within `inlier` of its camera depth `z`. A plane needs
    `min_points` inliers. Seeded: the same points give the same planes."""
    rng = np.random.default_rng(seed)
    planes: list[Plane] = []
    left = np.ones(len(points), bool)
    for _ in range(max_planes):
        idx = np.flatnonzero(left)
        if len(idx) < max(min_points, 3):
            break
        p = points[idx]
        tol = inlier * z[idx]
        best, best_n, best_d = None, None, 0.0
        for _ in range(tries):
            a, b, c = p[rng.choice(len(p), 3, replace=False)]
            n = np.cross(b - a, c - a)
            norm = np.linalg.norm(n)
            if norm < 1e-12:
                continue
            n /= norm
            on = np.abs(p @ n - n @ a) <= tol
            if best is None or on.sum() > best.sum():
                best, best_n, best_d = on, n, float(n @ a)
        if best is None or best.sum() < min_points:
            break
        # refit on the inliers (least squares), then take the inliers of the refit
        q = p[best]
        centre = q.mean(0)
        n = np.linalg.svd(q - centre)[2][-1]
        on = np.abs(p @ n - n @ centre) <= tol
        if on.sum() < min_points:
            n, on, centre = best_n, best, None
        offset = float(n @ centre) if centre is not None else best_d
        planes.append(Plane(normal=n, offset=offset, uv=uv[idx[on]]))
        left[idx[on]] = False
    return planes


def plane_depths(camera: PinholeCamera, window: Window, planes: list[Plane]) -> tuple[np.ndarray, np.ndarray]:
    """[P, h, w] each plane's camera z-depth along each pixel's ray (inf where the ray meets it behind or
    nearly parallel) and [P, h, w] the image distance from each pixel to the plane's nearest inlier point."""
    x0, y0, x1, y1 = window
    rays = window_rays(camera, window)
    shape = (y1 - y0, x1 - x0)
    depths, reach = np.full((len(planes), *shape), np.inf), np.full((len(planes), *shape), np.inf, np.float32)
    for i, pl in enumerate(planes):
        along = rays @ pl.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (pl.offset - camera.centre @ pl.normal) / along
        depths[i] = np.where(np.isfinite(t) & (t > NEAR) & (np.abs(along) > 1e-6), t, np.inf)
        seeds = np.ones(shape, np.uint8)
        cols = np.clip(np.floor(pl.uv[:, 0]).astype(int), 0, shape[1] - 1)
        rows = np.clip(np.floor(pl.uv[:, 1]).astype(int), 0, shape[0] - 1)
        seeds[rows, cols] = 0
        reach[i] = cv2.distanceTransform(seeds, cv2.DIST_L2, 3)
    return depths, reach


def complete_depth(camera: PinholeCamera, window: Window, depth: np.ndarray, missing: np.ndarray,
                   support: np.ndarray, set_points: np.ndarray | None, inlier: float = 0.02, max_planes: int = 4,
                   min_points: int = 12, tries: int = 200) -> np.ndarray:
    """The window's set z-depth `depth` (0: no surface) with the `missing` pixels given one from planes fitted to
    the set points around them: the `set_points` (world, the SfM points) that project into the window in front of
    the camera and not behind the NeRF's surface there, and the NeRF's surface at the `support` pixels (the set
    around the hole). A missing pixel takes the plane with an inlier point nearest to it in the image that its
    ray meets in front of the camera; it stays 0 where no plane was found."""
    out = depth.astype(np.float32, copy=True)
    if not missing.any():
        return out
    x0, y0 = window[:2]
    h, w = depth.shape
    pts, uvs, zs = [], [], []
    if set_points is not None and len(set_points):
        uv, z = camera.project(set_points)
        uv = uv - np.array([x0, y0])
        inside = (z > NEAR) & (uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < w) & (uv[:, 1] < h)
        uv, z, p = uv[inside], z[inside], set_points[inside]
        seen = depth[uv[:, 1].astype(int), uv[:, 0].astype(int)]
        visible = (seen <= 0) | (z <= seen * (1.0 + inlier))  # not hidden behind the NeRF's surface
        pts.append(p[visible]), uvs.append(uv[visible]), zs.append(z[visible])
    rows, cols = np.nonzero(support & (depth > 0))
    if len(rows):
        pick = np.linspace(0, len(rows) - 1, min(len(rows), MAX_NERF_POINTS)).astype(int)
        rows, cols = rows[pick], cols[pick]
        z = depth[rows, cols].astype(float)
        rays = window_rays(camera, window)[rows, cols]
        pts.append(camera.centre + rays * z[:, None]), uvs.append(np.stack([cols + 0.5, rows + 0.5], -1))
        zs.append(z)
    if not pts or sum(len(p) for p in pts) < min_points:
        return out
    planes = fit_planes(np.concatenate(pts), np.concatenate(uvs), np.concatenate(zs), inlier, max_planes,
                        min_points, tries)
    if not planes:
        return out
    depths, reach = plane_depths(camera, window, planes)
    reach = np.where(np.isfinite(depths), reach, np.inf)
    choice = reach.argmin(0)
    chosen = np.take_along_axis(depths, choice[None], 0)[0]
    fill = missing & np.isfinite(chosen)
    out[fill] = chosen[fill]
    return out
