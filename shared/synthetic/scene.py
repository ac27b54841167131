"""The static set: an axis-aligned room seen from inside plus axis-aligned furniture boxes.

World frame: metres, z up, floor at z = room.min[2]. Every face of the room and of each furniture box
carries its own seeded procedural texture (see `face_texture`), rich and non-repetitive so that SIFT
finds many distinct features on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from pydantic import BaseModel, Field, model_validator

Vec3 = tuple[float, float, float]

_AXIS_NAMES = ("x", "y", "z")
_ROOM_FACE_NAMES = {(0, 0): "wall_x0", (0, 1): "wall_x1", (1, 0): "wall_y0", (1, 1): "wall_y1",
                    (2, 0): "floor", (2, 1): "ceiling"}


class Box(BaseModel):
    """An axis-aligned box in world metres."""

    name: str
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self) -> "Box":
        if not all(a < b for a, b in zip(self.min, self.max)):
            raise ValueError(f"box {self.name}: min {self.min} must be below max {self.max} on every axis")
        return self

    def lo(self) -> np.ndarray:
        return np.asarray(self.min, dtype=float)

    def hi(self) -> np.ndarray:
        return np.asarray(self.max, dtype=float)


@dataclass(frozen=True)
class Face:
    """One rectangular face. `normal_sign` says which way along `axis` the free space lies."""

    index: int
    key: str  # e.g. "room/floor", "sofa_back/+y"
    axis: int
    coord: float  # plane position along `axis`
    normal_sign: int
    u_axis: int
    v_axis: int
    u_range: tuple[float, float]
    v_range: tuple[float, float]

    @property
    def area(self) -> float:
        return (self.u_range[1] - self.u_range[0]) * (self.v_range[1] - self.v_range[0])

    def normal(self) -> np.ndarray:
        n = np.zeros(3)
        n[self.axis] = self.normal_sign
        return n


def _box_faces(box: Box, first_index: int, inward: bool, prefix: str) -> list[Face]:
    faces = []
    lo, hi = box.lo(), box.hi()
    for axis in range(3):
        u_axis, v_axis = [a for a in range(3) if a != axis]
        for side in (0, 1):
            coord = float(hi[axis] if side else lo[axis])
            sign = (1 if side == 0 else -1) if inward else (1 if side else -1)
            name = _ROOM_FACE_NAMES[(axis, side)] if inward else f"{'+' if side else '-'}{_AXIS_NAMES[axis]}"
            faces.append(Face(
                index=first_index + len(faces), key=f"{prefix}/{name}", axis=axis, coord=coord,
                normal_sign=sign, u_axis=u_axis, v_axis=v_axis,
                u_range=(float(lo[u_axis]), float(hi[u_axis])), v_range=(float(lo[v_axis]), float(hi[v_axis])),
            ))
    return faces


def box_sdf(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Signed distance to an axis-aligned box: negative inside."""
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    q = np.abs(points - centre) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


class StaticScene(BaseModel):
    """The set without people: geometry plus the parameters its textures are regenerated from."""

    room: Box
    furniture: list[Box] = []
    texture_seed: int = 0
    texels_per_m: float = Field(200.0, gt=0)

    @model_validator(mode="after")
    def _furniture_inside(self) -> "StaticScene":
        lo, hi = self.room.lo(), self.room.hi()
        for box in self.furniture:
            if np.any(box.lo() < lo - 1e-9) or np.any(box.hi() > hi + 1e-9):
                raise ValueError(f"furniture {box.name} sticks out of the room")
        return self

    def faces(self) -> list[Face]:
        faces = _box_faces(self.room, 0, inward=True, prefix="room")
        for box in self.furniture:
            faces += _box_faces(box, len(faces), inward=False, prefix=box.name)
        return faces

    def is_occupied(self, points: np.ndarray) -> np.ndarray:
        """True for points outside the room or strictly inside a furniture box."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        occupied = np.any((p < self.room.lo()) | (p > self.room.hi()), axis=1)
        for box in self.furniture:
            occupied |= np.all((p > box.lo()) & (p < box.hi()), axis=1)
        return occupied.reshape(np.shape(points)[:-1])

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned distance (metres) from each point to the nearest room or furniture face."""
        p = np.asarray(points, dtype=float).reshape(-1, 3)
        dist = np.abs(box_sdf(p, self.room.lo(), self.room.hi()))
        for box in self.furniture:
            dist = np.minimum(dist, np.abs(box_sdf(p, box.lo(), box.hi())))
        return dist.reshape(np.shape(points)[:-1])

    def sample_surface_with_normals(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """`n` points uniform by area on exposed surfaces (not buried in furniture, the floor or a wall)."""
        faces = self.faces()
        areas = np.array([f.area for f in faces])
        points, normals = np.zeros((0, 3)), np.zeros((0, 3))
        while len(points) < n:
            m = max(2 * (n - len(points)), 64)
            idx = rng.choice(len(faces), size=m, p=areas / areas.sum())
            p = np.zeros((m, 3))
            nrm = np.zeros((m, 3))
            for fi in np.unique(idx):
                f, sel = faces[fi], idx == fi
                p[sel, f.axis] = f.coord
                p[sel, f.u_axis] = rng.uniform(*f.u_range, size=sel.sum())
                p[sel, f.v_axis] = rng.uniform(*f.v_range, size=sel.sum())
                nrm[sel] = f.normal()
            # a face is exposed where a step off it along its normal lands in free space
            exposed = ~self.is_occupied(p + 1e-4 * nrm)
            points = np.concatenate([points, p[exposed]])
            normals = np.concatenate([normals, nrm[exposed]])
        return points[:n], normals[:n]

    def sample_surface(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return self.sample_surface_with_normals(n, rng)[0]

    def free_floor(self, xy: np.ndarray, radius: float) -> np.ndarray:
        """True where a vertical cylinder of `radius` at floor position xy touches no furniture or wall."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        lo, hi = self.room.lo()[:2], self.room.hi()[:2]
        ok = np.all((xy > lo + radius) & (xy < hi - radius), axis=1)
        for box in self.furniture:
            b_lo, b_hi = box.lo()[:2], box.hi()[:2]
            gap = np.maximum(np.maximum(b_lo - xy, xy - b_hi), 0.0)  # 2D distance to the footprint
            ok &= np.hypot(gap[:, 0], gap[:, 1]) > radius
        return ok

    def region_of_interest(self) -> np.ndarray:
        """Where every shot looks: the middle of the sofa and table group (or the room centre)."""
        group = [b for b in self.furniture if b.name.startswith(("sofa", "table"))] or self.furniture
        if not group:
            return (self.room.lo() + self.room.hi()) / 2
        lo = np.min([b.lo() for b in group], axis=0)
        hi = np.max([b.hi() for b in group], axis=0)
        centre = (lo + hi) / 2
        centre[2] = self.room.lo()[2] + 0.7
        return centre


def make_living_room(rng: np.random.Generator, texels_per_m: float = 200.0) -> StaticScene:
    """A sitcom living room: sofa against the back wall (y max), coffee table, shelf, cabinet, armchair."""
    w, d, h = rng.uniform(5.8, 6.8), rng.uniform(5.6, 6.4), rng.uniform(2.5, 2.8)
    cx = w / 2 + rng.uniform(-0.3, 0.3)
    sw = rng.uniform(1.9, 2.3) / 2  # half sofa width

    def box(name: str, x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> Box:
        return Box(name=name, min=(x0, y0, z0), max=(x1, y1, z1))

    furniture = [
        box("sofa_back", cx - sw, cx + sw, d - 0.25, d, 0.0, 0.88),
        box("sofa_seat", cx - sw + 0.2, cx + sw - 0.2, d - 0.95, d - 0.25, 0.0, 0.45),
        box("sofa_arm_left", cx - sw, cx - sw + 0.2, d - 0.95, d - 0.25, 0.0, 0.64),
        box("sofa_arm_right", cx + sw - 0.2, cx + sw, d - 0.95, d - 0.25, 0.0, 0.64),
        box("table_top", cx - 0.6, cx + 0.6, d - 1.95, d - 1.35, 0.36, 0.42),
        box("table_leg_left", cx - 0.55, cx - 0.49, d - 1.9, d - 1.4, 0.0, 0.36),
        box("table_leg_right", cx + 0.49, cx + 0.55, d - 1.9, d - 1.4, 0.0, 0.36),
        box("shelf", cx + sw + 0.35, cx + sw + 1.15, d - 0.4, d, 0.0, 1.9),
        box("cabinet", cx - sw - 1.05, cx - sw - 0.3, d - 0.5, d, 0.0, 0.8),
        box("lamp", cx - sw - 0.8, cx - sw - 0.55, d - 0.35, d - 0.1, 0.8, 1.35),
        box("picture", cx - 0.55, cx + 0.55, d - 0.04, d, 1.3, 1.95),
        box("armchair_seat", 0.35, 1.05, d - 2.7, d - 1.9, 0.0, 0.45),
        box("armchair_back", 0.2, 0.35, d - 2.7, d - 1.9, 0.0, 0.9),
    ]
    return StaticScene(room=Box(name="room", min=(0.0, 0.0, 0.0), max=(w, d, h)), furniture=furniture,
                       texture_seed=int(rng.integers(2**31)), texels_per_m=texels_per_m)


# --- procedural textures -------------------------------------------------------------------------


def value_noise(h: int, w: int, rng: np.random.Generator, cells: tuple[int, ...] = (96, 40, 16, 6, 3),
                channels: int = 3) -> np.ndarray:
    """Multi-octave value noise in [0, 1], (h, w, channels) float32."""
    out = np.zeros((h, w, channels), np.float32)
    total = 0.0
    for cell in cells:
        gh, gw = h // cell + 3, w // cell + 3
        grid = rng.random((gh, gw, channels), dtype=np.float32)
        up = cv2.resize(grid, (gw * cell, gh * cell), interpolation=cv2.INTER_CUBIC)
        up = up.reshape(gh * cell, gw * cell, channels)
        oy, ox = rng.integers(cell), rng.integers(cell)
        amp = cell ** 0.4
        cv2.scaleAdd(up[oy:oy + h, ox:ox + w], amp, out, dst=out)
        total += amp
    out *= 1.0 / total
    # stretch contrast: the sum of octaves clusters around 0.5
    return np.clip((out - 0.5) * 2.2 + 0.5, 0.0, 1.0)


def _random_colour(rng: np.random.Generator, base: np.ndarray) -> tuple[float, float, float]:
    c = base * rng.uniform(0.2, 1.3) + rng.uniform(-90, 90, 3) if rng.random() < 0.7 else rng.uniform(0, 255, 3)
    return tuple(float(v) for v in np.clip(c, 0, 255))


def procedural_texture(h: int, w: int, rng: np.random.Generator, base_colour: np.ndarray | None = None,
                       shape_density: float = 1.0 / 150.0, max_radius: float = 64.0) -> np.ndarray:
    """A rich non-repetitive texture, (h, w, 3) uint8 RGB: value noise under a collage of discs, boxes, lines."""
    base = np.asarray(base_colour if base_colour is not None else rng.uniform(60, 200, 3), dtype=float)
    noise = value_noise(h, w, rng, cells=(96, 40, 16, 6))
    canvas = np.ascontiguousarray((noise * 0.6 + 0.4 * base / 255.0) * 255).astype(np.uint8)
    n_shapes = int(h * w * shape_density)
    radii = np.sort(np.exp(rng.uniform(np.log(2.0), np.log(max_radius), n_shapes)))[::-1]
    for r in radii:  # largest first so small detail stays on top
        colour = _random_colour(rng, base)
        cx, cy = float(rng.uniform(-r, w + r)), float(rng.uniform(-r, h + r))
        kind = rng.random()
        if kind < 0.4:
            cv2.circle(canvas, (int(cx), int(cy)), max(int(r), 1), colour, -1, cv2.LINE_AA)
        elif kind < 0.75:
            ang = rng.uniform(0, np.pi)
            a, b = r, r * rng.uniform(0.2, 1.0)
            corners = np.array([[-a, -b], [a, -b], [a, b], [-a, b]])
            rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
            pts = (corners @ rot.T + [cx, cy]).astype(np.int32)
            if rng.random() < 0.7:
                cv2.fillPoly(canvas, [pts], colour, cv2.LINE_AA)
            else:
                cv2.polylines(canvas, [pts], True, colour, max(1, int(r / 8)), cv2.LINE_AA)
        else:
            ang = rng.uniform(0, np.pi)
            dx, dy = 2 * r * np.cos(ang), 2 * r * np.sin(ang)
            cv2.line(canvas, (int(cx - dx), int(cy - dy)), (int(cx + dx), int(cy + dy)), colour,
                     max(1, int(r / 6)), cv2.LINE_AA)
    fine = value_noise(h, w, rng, cells=(12, 4, 2), channels=1)
    out = canvas.astype(np.float32) * (0.5 + 0.5 * fine)
    return np.clip(out, 0, 255).astype(np.uint8)


def face_texture(scene: StaticScene, face: Face) -> np.ndarray:
    """The seeded texture of one face, (rows along v, cols along u, 3) uint8, with its brightness baked in."""
    rng = np.random.default_rng([scene.texture_seed, face.index])
    res = scene.texels_per_m
    w = int(np.ceil((face.u_range[1] - face.u_range[0]) * res)) + 2
    h = int(np.ceil((face.v_range[1] - face.v_range[0]) * res)) + 2
    tex = procedural_texture(h, w, rng)
    brightness = rng.uniform(0.6, 1.0)  # a per-face shading term so adjacent faces differ
    return (tex.astype(np.float32) * brightness).astype(np.uint8)
