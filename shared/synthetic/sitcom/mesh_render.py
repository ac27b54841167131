"""Actors' meshes ray cast with Embree (trimesh + embreex) and composed with the set's renderer by depth.

Why Embree: a CPU BVH ray caster through a well-kept library; ~0.5 M rays/s per core here, exact first hits,
barycentric normals for smooth shading. Rays go through the same sub-pixel grid as the set's renderer
(`SceneRenderer`, shared/synthetic/render.py), so a sample shows a person where the person's camera-space
depth is below the set's depth of that pixel."""

from __future__ import annotations

import dataclasses

import numpy as np
import trimesh
from trimesh.ray.ray_pyembree import RayMeshIntersector

from shared.synthetic.render import PinholeCamera, box_pool

KEY_LIGHT = np.array([0.25, -0.65, 0.72]) / np.linalg.norm([0.25, -0.65, 0.72])
AMBIENT = 0.42


@dataclasses.dataclass(frozen=True)
class MeshLayer:
    """The people of one frame seen by one camera, per pixel."""

    rgb: np.ndarray  # (H, W, 3) float, the people's colour where covered (0 elsewhere)
    coverage: np.ndarray  # (H, W) float in [0, 1]: share of the pixel's samples showing a person in front of the set
    labels: np.ndarray  # (H, W) uint8: 1 + index of the person covering most of the pixel (>= half), 0 none
    depth: np.ndarray  # (H, W, P) float: each person's nearest camera-space depth in the pixel (inf: not hit)
    unoccluded_pixels: np.ndarray  # (P,) pixels each person covers in front of the set, other people ignored


def _min_pool(a: np.ndarray, s: int) -> np.ndarray:
    """Min over s x s blocks (strided slices: much faster than a reshaped reduction over two axes)."""
    out = a[::s, ::s].copy()
    for i in range(s):
        for j in range(s):
            np.minimum(out, a[i::s, j::s], out=out)
    return out


def _person_rect(camera: PinholeCamera, verts: np.ndarray, s: int) -> tuple[int, int, int, int] | None:
    """Supersampled (x0, y0, x1, y1) bounds of the person's projection, None if out of view."""
    uv, z = camera.project(verts)
    front = z > 0.05
    if not front.any():
        return None
    x0, y0 = np.floor(uv[front].min(0) * s).astype(int) - 1
    x1, y1 = np.ceil(uv[front].max(0) * s).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, camera.width * s), min(y1, camera.height * s)
    return (x0, y0, x1, y1) if x0 < x1 and y0 < y1 else None


def cast_people(camera: PinholeCamera, meshes: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
                set_depth: np.ndarray, supersample: int = 2) -> MeshLayer:
    """`meshes`: per person (vertices [V,3] world, faces [F,3], vertex colours [V,3] 0..255).

    Samples are kept only inside the union of the people's screen rectangles (whole pixels): outside it no
    ray can hit anyone, and pooling full supersampled frames was most of a frame's cost."""
    h, w, s = camera.height, camera.width, supersample
    n = len(meshes)
    coverage, rgb = np.zeros((h, w)), np.zeros((h, w, 3))
    labels = np.zeros((h, w), np.uint8)
    per_depth = np.full((h, w, n), np.inf)
    alone = np.zeros(n)
    rects = {p: r for p, (verts, _, _) in enumerate(meshes) if (r := _person_rect(camera, verts, s)) is not None}
    if not rects:
        return MeshLayer(rgb=rgb, coverage=coverage, labels=labels, depth=per_depth, unoccluded_pixels=alone)
    # the region: whole output pixels covering every rectangle
    X0, Y0 = (min(r[i] for r in rects.values()) // s * s for i in (0, 1))
    X1, Y1 = (-(-max(r[i] for r in rects.values()) // s) * s for i in (2, 3))
    R, c = camera.camtoworld[:3, :3], camera.camtoworld[:3, 3]
    K_inv = np.linalg.inv(np.diag([s, s, 1.0]) @ camera.K)
    region = (Y1 - Y0, X1 - X0)
    t_best = np.full(region, np.inf)
    who = np.full(region, -1, np.int64)
    colour = np.zeros((*region, 3))
    for p, (x0, y0, x1, y1) in rects.items():
        verts, faces, vcol = meshes[p]
        cols, rows = np.meshgrid(np.arange(x0, x1) + 0.5, np.arange(y0, y1) + 0.5)
        pix = np.stack([cols.ravel(), rows.ravel(), np.ones(cols.size)], 1)
        dirs = (pix @ K_inv.T) @ R.T  # camera z = 1: the hit's ray parameter is its depth
        mesh = trimesh.Trimesh(verts, faces, process=False)
        hits, ray, tri = RayMeshIntersector(mesh).intersects_location(
            np.broadcast_to(c, dirs.shape), dirs / np.linalg.norm(dirs, axis=1, keepdims=True), multiple_hits=False)
        if len(ray) == 0:
            continue
        depth = (hits - c) @ R[:, 2]
        r_img, c_img = np.divmod(ray, x1 - x0)
        r_img, c_img = r_img + y0, c_img + x0
        in_front = depth < set_depth[r_img // s, c_img // s]
        alone[p] = in_front.sum() / (s * s)
        bary = trimesh.triangles.points_to_barycentric(mesh.triangles[tri], hits)
        corners = faces[tri]
        normal = np.einsum("nk,nkd->nd", bary, mesh.vertex_normals[corners])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        albedo = np.einsum("nk,nkd->nd", bary, vcol[corners])
        shade = AMBIENT + (1 - AMBIENT) * np.clip(normal @ KEY_LIGHT, 0.0, 1.0)
        rr, cc = r_img - Y0, c_img - X0
        closer = in_front & (depth < t_best[rr, cc])
        rr, cc = rr[closer], cc[closer]
        t_best[rr, cc] = depth[closer]
        who[rr, cc] = p
        colour[rr, cc] = albedo[closer] * shade[closer, None]
        pd = np.full(region, np.inf)
        pd[r_img - Y0, c_img - X0] = depth
        per_depth[Y0 // s:Y1 // s, X0 // s:X1 // s, p] = _min_pool(pd, s)
    out = (slice(Y0 // s, Y1 // s), slice(X0 // s, X1 // s))
    coverage[out] = box_pool((who >= 0).astype(float), s)
    rgb[out] = box_pool(colour, s)
    share = np.stack([box_pool((who == p).astype(float), s) for p in range(n)], -1)
    labels[out] = np.where(share.max(-1) >= 0.5, share.argmax(-1) + 1, 0)
    return MeshLayer(rgb=rgb, coverage=coverage, labels=labels, depth=per_depth, unoccluded_pixels=alone)


def compose(set_rgb: np.ndarray, layer: MeshLayer) -> np.ndarray:
    """The frame: the set where no person covers a sample, the people's shaded colour where one does (float)."""
    return set_rgb.astype(float) * (1.0 - layer.coverage[..., None]) + layer.rgb
