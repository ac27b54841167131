"""Vectorised numpy ray casting of the static set and the person occluders.

Pixel convention (COLMAP's): pixel (col, row) covers [col, col+1) x [row, row+1) and its centre is at
(col + 0.5, row + 0.5), so a principal point of (width/2, height/2) is the image centre. Rays are cast
with direction K^-1 (u, v, 1) rotated to world, so the ray parameter t is the camera-space depth z.
Textures are sampled bilinearly from mip pyramids at the level matching each pixel's footprint
(trilinear), and the image is optionally supersampled on a regular grid inside each pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from shared.contracts.cameras import CameraFrame
from shared.geometry.conventions import project
from shared.synthetic.occluders import (
    PersonPose,
    Primitive,
    person_primitives,
    person_texture,
    person_texture_coords,
)
from shared.synthetic.scene import StaticScene, face_texture

_LIGHT = np.array([0.35, -0.55, 0.76]) / np.linalg.norm([0.35, -0.55, 0.76])
_NEAR = 0.05


@dataclass(frozen=True)
class PinholeCamera:
    K: np.ndarray  # 3x3, pixels
    camtoworld: np.ndarray  # 4x4, OpenCV axes
    width: int
    height: int

    @classmethod
    def from_frame(cls, frame: CameraFrame) -> PinholeCamera:
        return cls(frame.K(), frame.c2w(), frame.width, frame.height)

    @property
    def centre(self) -> np.ndarray:
        return self.camtoworld[:3, 3]

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (n, 2) and camera-space depth (n,) of world points."""
        return project(self.K, self.camtoworld, points)


@dataclass(frozen=True)
class RenderResult:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 camera-space z of the nearest surface, people included
    static_depth: np.ndarray  # (H, W) float32 camera-space z of the set alone
    occluder_mask: np.ndarray  # (H, W) bool, True where any sample inside the pixel sees a person
    occluder_coverage: np.ndarray  # (H, W) float32, fraction of the pixel's samples that see a person


def _pyramid(tex: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    levels = [tex]
    while min(levels[-1].shape[:2]) >= 2 * min_size:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


def sample_image(image: np.ndarray, x: np.ndarray, y: np.ndarray, interpolation: int = cv2.INTER_LINEAR,
                 wrap_x: bool = False) -> np.ndarray:
    """`image` (h, w) or (h, w, c), any dtype cv2.remap takes, at float coordinates (pixel or texel centres at
    integers): (n, c) in the image's dtype, the border replicated (or wrapped in x)."""
    n = len(x)
    cols = 1024  # cv2.remap wants maps below 32767 a side: lay the samples out as rows of a 2D map
    rows = max(-(-n // cols), 1)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    border = cv2.BORDER_WRAP if wrap_x else cv2.BORDER_REPLICATE
    if wrap_x:
        mx[:n] = np.mod(x, image.shape[1])
        # BORDER_WRAP wraps rows too: keep them inside the image
        my[:n] = np.clip(y, 0, image.shape[0] - 1)
    out = cv2.remap(image, mx.reshape(rows, cols), my.reshape(rows, cols), interpolation, borderMode=border)
    return out.reshape(rows * cols, -1)[:n]


def _bilinear(tex: np.ndarray, x: np.ndarray, y: np.ndarray, wrap_x: bool = False) -> np.ndarray:
    """Sample (h, w, 3) uint8 at float texel-index coordinates (texel centres at integers), (n, 3) float32."""
    return sample_image(tex, x, y, cv2.INTER_LINEAR, wrap_x).astype(np.float32)


def _trilinear(levels: list[np.ndarray], x: np.ndarray, y: np.ndarray, footprint: np.ndarray,
               wrap_x: bool = False) -> np.ndarray:
    """Mip-mapped lookup: `footprint` is the pixel's size in level-0 texels."""
    level = np.clip(np.log2(np.maximum(footprint, 1.0)), 0, len(levels) - 1)
    l0 = np.minimum(np.floor(level).astype(np.int64), len(levels) - 1)
    frac = (level - l0)[:, None]
    out = np.zeros((len(x), 3), np.float32)
    for lv in np.unique(l0):
        sel = l0 == lv
        s0 = 2.0 ** -lv
        c0 = _bilinear(levels[lv], (x[sel] + 0.5) * s0 - 0.5, (y[sel] + 0.5) * s0 - 0.5, wrap_x)
        if lv + 1 < len(levels):
            s1 = s0 / 2
            c1 = _bilinear(levels[lv + 1], (x[sel] + 0.5) * s1 - 0.5, (y[sel] + 0.5) * s1 - 0.5, wrap_x)
            out[sel] = c0 * (1 - frac[sel]) + c1 * frac[sel]
        else:
            out[sel] = c0
    return out


def _screen_rect(camera: PinholeCamera, K: np.ndarray, shape: tuple[int, int], lo: np.ndarray,
                 hi: np.ndarray) -> tuple[int, int, int, int] | None:
    """Row/col bounds of the rays that can hit the box lo..hi; None if it is out of view."""
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    R, c = camera.camtoworld[:3, :3], camera.camtoworld[:3, 3]
    cam = (corners - c) @ R
    h, w = shape
    if np.all(cam[:, 2] <= _NEAR):
        return None
    if np.any(cam[:, 2] <= _NEAR):
        return 0, h, 0, w
    uv = (cam @ K.T)[:, :2] / cam[:, 2:3]
    c0, c1 = int(np.floor(uv[:, 0].min())) - 1, int(np.ceil(uv[:, 0].max())) + 1
    r0, r1 = int(np.floor(uv[:, 1].min())) - 1, int(np.ceil(uv[:, 1].max())) + 1
    r0, r1, c0, c1 = max(r0, 0), min(r1, h), max(c0, 0), min(c1, w)
    if r0 >= r1 or c0 >= c1:
        return None
    return r0, r1, c0, c1


def _ray_grid(camera: PinholeCamera, supersample: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Origin (3,), world directions (H*s, W*s, 3) with camera z = 1, and the supersampled K."""
    s = supersample
    K = np.diag([s, s, 1.0]) @ camera.K
    A = (camera.camtoworld[:3, :3] @ np.linalg.inv(K)).astype(np.float32)
    u = np.arange(camera.width * s, dtype=np.float32) + 0.5
    v = np.arange(camera.height * s, dtype=np.float32)[:, None] + 0.5
    d = np.empty((camera.height * s, camera.width * s, 3), np.float32)
    for k in range(3):
        d[..., k] = A[k, 0] * u + A[k, 1] * v + A[k, 2]
    return camera.camtoworld[:3, 3].copy(), d, K


def box_pool(a: np.ndarray, s: int) -> np.ndarray:
    """Mean over s x s blocks."""
    if s == 1:
        return a
    out = np.zeros_like(a[::s, ::s])
    for i in range(s):
        for j in range(s):
            out += a[i::s, j::s]
    return out / (s * s)


def _groups(labels: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """(label, flat indices) for every label >= 0."""
    idx = np.flatnonzero(labels >= 0)
    if len(idx) == 0:
        return []
    lab = labels[idx]
    order = np.argsort(lab, kind="stable")
    idx, lab = idx[order], lab[order]
    cuts = np.flatnonzero(np.diff(lab)) + 1
    return [(int(g[0]), i) for g, i in zip(np.split(lab, cuts), np.split(idx, cuts))]


@dataclass(frozen=True)
class CoverageProbe:
    renderer: SceneRenderer
    camera: PinholeCamera
    origin: np.ndarray
    d: np.ndarray
    K: np.ndarray
    t_static: np.ndarray

    def coverage(self, people: Sequence[PersonPose]) -> float:
        """Fraction of the image where a person is in front of the set."""
        t_people, _, _ = self.renderer.trace_people(self.camera, self.origin, self.d, self.K, people)
        return float(np.mean(t_people < self.t_static))


class SceneRenderer:
    """Renders a `StaticScene` with people. Holds the scene's texture pyramids (built once)."""

    def __init__(self, scene: StaticScene) -> None:
        self.scene = scene
        self.faces = scene.faces()
        self._face_levels: dict[int, list[np.ndarray]] = {}
        self._person_levels: dict[tuple[int, float], list[np.ndarray]] = {}

    # --- geometry -------------------------------------------------------------------------------

    def trace_static(self, camera: PinholeCamera, origin: np.ndarray, d: np.ndarray,
                     K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest set hit per ray of the grid d (h, w, 3): depth t and face index."""
        room = self.scene.room
        lo, hi = room.lo(), room.hi()
        t_best = np.full(d.shape[:2], np.inf, np.float32)
        face = np.full(d.shape[:2], -1, np.int16)
        o32 = origin.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            for axis in range(3):
                da = d[..., axis]
                t = np.float32(np.where(da > 0, hi[axis], lo[axis]) - origin[axis]) / da
                t = np.where(np.isfinite(t) & (t > 0), t, np.inf)
                closer = t < t_best
                t_best[closer] = t[closer]
                face[closer] = (2 * axis + (da > 0))[closer]
            # furniture: the camera is outside every box, so only faces turned towards it can be hit
            for f in self.faces[6:]:
                if (origin[f.axis] - f.coord) * f.normal_sign <= 0:
                    continue
                lo = np.array([f.coord] * 3)
                hi = lo.copy()
                lo[[f.u_axis, f.v_axis]] = f.u_range[0], f.v_range[0]
                hi[[f.u_axis, f.v_axis]] = f.u_range[1], f.v_range[1]
                rect = _screen_rect(camera, K, d.shape[:2], lo, hi)
                if rect is None:
                    continue
                r0, r1, c0, c1 = rect
                ds = d[r0:r1, c0:c1]
                t = np.float32(f.coord - origin[f.axis]) / ds[..., f.axis]
                pu = o32[f.u_axis] + t * ds[..., f.u_axis]
                pv = o32[f.v_axis] + t * ds[..., f.v_axis]
                tb = t_best[r0:r1, c0:c1]
                hit = ((t > 0) & (t < tb) & (pu >= f.u_range[0]) & (pu <= f.u_range[1])
                       & (pv >= f.v_range[0]) & (pv <= f.v_range[1]))
                tb[hit] = t[hit]
                face[r0:r1, c0:c1][hit] = f.index
        return t_best, face

    def trace_people(self, camera: PinholeCamera, origin: np.ndarray, d: np.ndarray, K: np.ndarray,
                     people: Sequence[PersonPose]) -> tuple[np.ndarray, np.ndarray, list[tuple[int, Primitive]]]:
        """Nearest person hit per ray: depth t (inf where none) and an index into the returned
        (person index, primitive) list (-1 where none)."""
        t_best = np.full(d.shape[:2], np.inf)
        which = np.full(d.shape[:2], -1, np.int16)
        prims = [(i, prim) for i, pose in enumerate(people) for prim in person_primitives(pose)]
        for j, (_, prim) in enumerate(prims):
            rect = _screen_rect(camera, K, d.shape[:2], *prim.bounds())
            if rect is None:
                continue
            r0, r1, c0, c1 = rect
            shape = (r1 - r0, c1 - c0)
            t = prim.intersect(origin, d[r0:r1, c0:c1].reshape(-1, 3)).reshape(shape)
            tb = t_best[r0:r1, c0:c1]
            closer = t < tb
            t_best[r0:r1, c0:c1] = np.where(closer, t, tb)
            which[r0:r1, c0:c1] = np.where(closer, j, which[r0:r1, c0:c1])
        return t_best, which, prims

    def coverage_probe(self, camera: PinholeCamera, scale: float = 0.25) -> CoverageProbe:
        """A cheap low-resolution view for measuring how much of the image people cover."""
        small = PinholeCamera(np.diag([scale, scale, 1.0]) @ camera.K, camera.camtoworld,
                              max(round(camera.width * scale), 1), max(round(camera.height * scale), 1))
        origin, d, K = _ray_grid(small, 1)
        t_static, _ = self.trace_static(small, origin, d, K)
        return CoverageProbe(self, small, origin, d, K, t_static)

    # --- shading --------------------------------------------------------------------------------

    def _person_pyramid(self, pose: PersonPose) -> list[np.ndarray]:
        key = (pose.appearance_seed, pose.shape.height)
        if key not in self._person_levels:
            self._person_levels[key] = _pyramid(person_texture(pose, self.scene.texels_per_m))
        return self._person_levels[key]

    def _face_pyramid(self, fid: int) -> list[np.ndarray]:
        # built on first sight: faces no camera sees (the wall behind them, buried faces) cost nothing
        if fid not in self._face_levels:
            self._face_levels[fid] = _pyramid(face_texture(self.scene, self.faces[fid]))
        return self._face_levels[fid]

    def _shade_static(self, origin: np.ndarray, d: np.ndarray, t: np.ndarray, face: np.ndarray,
                      focal: float) -> np.ndarray:
        d_flat, t_flat, face_flat = d.reshape(-1, 3), t.reshape(-1), face.reshape(-1)
        rgb = np.zeros((t.size, 3), np.float32)
        res = self.scene.texels_per_m
        for fid, idx in _groups(face_flat):
            f = self.faces[fid]
            ds, ts = d_flat[idx], t_flat[idx]
            x = (origin[f.u_axis] + ts * ds[:, f.u_axis] - f.u_range[0]) * res - 0.5
            y = (origin[f.v_axis] + ts * ds[:, f.v_axis] - f.v_range[0]) * res - 0.5
            cos = np.abs(ds[:, f.axis]) / np.sqrt(np.einsum("ij,ij->i", ds, ds))
            footprint = res * ts / (focal * np.maximum(cos, 0.05))
            rgb[idx] = _trilinear(self._face_pyramid(fid), x, y, footprint)
        return rgb.reshape(*t.shape, 3)

    def _shade_people(self, origin: np.ndarray, d: np.ndarray, t: np.ndarray, which: np.ndarray,
                      prims: list[tuple[int, Primitive]], people: Sequence[PersonPose], focal: float,
                      rgb: np.ndarray) -> None:
        res = self.scene.texels_per_m
        d_flat, t_flat, rgb_flat = d.reshape(-1, 3), t.reshape(-1), rgb.reshape(-1, 3)
        for j, idx in _groups(which.reshape(-1)):
            i, prim = prims[j]
            ds, ts = d_flat[idx].astype(float), t_flat[idx]
            points = origin + ts[:, None] * ds
            normals = prim.normal_at(points)
            x, y = person_texture_coords(people[i], points, res)
            cos = np.abs(np.einsum("ij,ij->i", normals, ds)) / np.sqrt(np.einsum("ij,ij->i", ds, ds))
            footprint = res * ts / (focal * np.maximum(cos, 0.05))
            colour = _trilinear(self._person_pyramid(people[i]), x - 0.5, y - 0.5, footprint, wrap_x=True)
            light = 0.55 + 0.45 * np.clip(normals @ _LIGHT, 0.0, 1.0)
            rgb_flat[idx] = colour * light[:, None].astype(np.float32)

    def render(self, camera: PinholeCamera, people: Sequence[PersonPose] = (), supersample: int = 2) -> RenderResult:
        origin, d, K = _ray_grid(camera, supersample)
        t_static, face = self.trace_static(camera, origin, d, K)
        t_people, which, prims = self.trace_people(camera, origin, d, K, people)
        on_person = t_people < t_static
        rgb = self._shade_static(origin, d, t_static, np.where(on_person, -1, face), K[0, 0])
        self._shade_people(origin, d, t_people, np.where(on_person, which, -1), prims, people, K[0, 0], rgb)
        s = supersample
        t_all = np.minimum(t_static, t_people)
        # mean inverse depth over the samples: exact at the pixel centre on any plane
        static_depth = 1.0 / box_pool(1.0 / t_static, s)
        depth = 1.0 / box_pool(1.0 / t_all, s)
        coverage = box_pool(on_person.astype(np.float32), s)
        return RenderResult(
            rgb=np.clip(np.rint(box_pool(rgb, s)), 0, 255).astype(np.uint8),
            depth=depth.astype(np.float32),
            static_depth=static_depth.astype(np.float32),
            occluder_mask=coverage > 0,
            occluder_coverage=coverage.astype(np.float32),
        )
