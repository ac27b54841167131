"""Person-shaped moving occluders: a union of a sphere head, an ellipsoid torso and capsule legs and arms.

A person stands on the floor (z = 0) at (x, y), facing `yaw` (radians, 0 = +y). Local body frame:
x to the person's right, y forward, z up. Their clothes are a cylindrical texture map around the body
axis (column = angle around the axis, row = height from the top of the head) so features move with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from shared.synthetic.scene import procedural_texture

TEXTURE_RADIUS_M = 0.2  # radius of the cylinder the clothing texture is wrapped on
FOOTPRINT_RADIUS_M = 0.35  # a disc on the floor that holds the whole person, arms and stride included


class PersonShape(BaseModel):
    height: float = Field(1.75, ge=1.2, le=2.2)
    head_radius: float = 0.115
    torso_radii: tuple[float, float, float] = (0.19, 0.12, 0.35)  # half width, half depth, half height
    leg_radius: float = 0.075
    hip_half_width: float = 0.095
    arm_radius: float = 0.045
    shoulder_half_width: float = 0.23

    @classmethod
    def from_height(cls, height: float) -> "PersonShape":
        s = height / 1.75
        return cls(height=height, head_radius=0.115 * s, torso_radii=(0.19 * s, 0.12 * s, 0.35 * s),
                   leg_radius=0.075 * s, hip_half_width=0.095 * s, arm_radius=0.045 * s,
                   shoulder_half_width=0.23 * s)


class PersonPose(BaseModel):
    """Where one person stands in one frame."""

    person_id: int
    x: float
    y: float
    yaw: float = 0.0
    stride: float = 0.0  # metres the left foot is ahead of the hip (the right foot is behind by as much)
    shape: PersonShape = PersonShape()
    appearance_seed: int = 0


def _sphere_roots(oc: np.ndarray, d: np.ndarray, radius: float) -> np.ndarray:
    """First positive t of |oc + t d| = radius for one origin offset oc (3,) and many directions d (n, 3)."""
    a = np.einsum("ij,ij->i", d, d)
    b = d @ oc
    disc = b * b - a * (oc @ oc - radius**2)
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where(t > 1e-6, t, np.inf)  # nan (no real root) compares False


@dataclass(frozen=True)
class Sphere:
    centre: np.ndarray
    radius: float

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        return _sphere_roots(origin - self.centre, d, self.radius)

    def normal_at(self, points: np.ndarray) -> np.ndarray:
        return (points - self.centre) / self.radius

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.centre - self.radius, self.centre + self.radius


@dataclass(frozen=True)
class Ellipsoid:
    centre: np.ndarray
    rotation: np.ndarray  # columns: the ellipsoid's axes in world
    radii: np.ndarray

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        o_local = self.rotation.T @ (origin - self.centre) / self.radii
        return _sphere_roots(o_local, (d @ self.rotation) / self.radii, 1.0)

    def normal_at(self, points: np.ndarray) -> np.ndarray:
        n = (((points - self.centre) @ self.rotation) / self.radii**2) @ self.rotation.T
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        half = np.sqrt(((self.rotation * self.radii) ** 2).sum(axis=1))
        return self.centre - half, self.centre + half


@dataclass(frozen=True)
class Capsule:
    a: np.ndarray
    b: np.ndarray
    radius: float

    def intersect(self, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        # union of the finite cylinder body and the two end spheres: the first entry into a union of
        # convex pieces, seen from outside all of them, is the first entry into any piece
        axis = self.b - self.a
        length = float(np.linalg.norm(axis))
        u = axis / length
        oa = origin - self.a
        w = oa - (oa @ u) * u
        du = d @ u
        v = d - du[:, None] * u
        qa = np.einsum("ij,ij->i", v, v)
        qb = v @ w
        disc = qb * qb - qa * (w @ w - self.radius**2)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-qb - np.sqrt(disc)) / qa
            h = oa @ u + t * du
            t = np.where((t > 1e-6) & (h >= 0) & (h <= length), t, np.inf)
        t = np.minimum(t, _sphere_roots(oa, d, self.radius))
        return np.minimum(t, _sphere_roots(origin - self.b, d, self.radius))

    def normal_at(self, points: np.ndarray) -> np.ndarray:
        axis = self.b - self.a
        length = float(np.linalg.norm(axis))
        u = axis / length
        h = np.clip((points - self.a) @ u, 0, length)
        n = points - self.a - h[:, None] * u
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.minimum(self.a, self.b) - self.radius, np.maximum(self.a, self.b) + self.radius


Primitive = Sphere | Ellipsoid | Capsule


def _yaw_rotation(yaw: float) -> np.ndarray:
    """Columns: the body's right, forward and up axes in world (yaw 0 faces +y)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def person_primitives(pose: PersonPose) -> list[Primitive]:
    sh = pose.shape
    rot = _yaw_rotation(pose.yaw)
    base = np.array([pose.x, pose.y, 0.0])

    def at(x: float, y: float, z: float) -> np.ndarray:
        return base + rot @ np.array([x, y, z])

    hip_z = 0.5 * sh.height
    torso_z = sh.height - 2 * sh.head_radius - sh.torso_radii[2] + 0.03
    shoulder_z = torso_z + 0.75 * sh.torso_radii[2]
    prims: list[Primitive] = [
        Sphere(at(0, 0, sh.height - sh.head_radius), sh.head_radius),
        Ellipsoid(at(0, 0, torso_z), rot, np.asarray(sh.torso_radii)),
    ]
    for side, step in ((-1, pose.stride), (1, -pose.stride)):
        foot = at(side * sh.hip_half_width, step, sh.leg_radius)
        prims.append(Capsule(foot, at(side * sh.hip_half_width, 0, hip_z), sh.leg_radius))
        hand = at(side * (sh.shoulder_half_width + 0.03), -0.6 * step, hip_z - 0.05)
        prims.append(Capsule(at(side * sh.shoulder_half_width, 0, shoulder_z), hand, sh.arm_radius))
    return prims


def person_bounds(pose: PersonPose) -> tuple[np.ndarray, np.ndarray]:
    bounds = [prim.bounds() for prim in person_primitives(pose)]
    return np.min([b[0] for b in bounds], axis=0), np.max([b[1] for b in bounds], axis=0)


def intersect_person(pose: PersonPose, origin: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hit per ray: t (inf where missed) and the world normal there."""
    prims = person_primitives(pose)
    t = np.full(len(d), np.inf)
    which = np.full(len(d), -1)
    for i, prim in enumerate(prims):
        ti = prim.intersect(origin, d)
        closer = ti < t
        t, which = np.where(closer, ti, t), np.where(closer, i, which)
    normal = np.zeros((len(d), 3))
    for i, prim in enumerate(prims):
        sel = which == i
        normal[sel] = prim.normal_at(origin + t[sel, None] * d[sel])
    return t, normal


def person_texture_coords(pose: PersonPose, points: np.ndarray, texels_per_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Column and row (texels) of world points on the person in their cylindrical clothing map."""
    rot = _yaw_rotation(pose.yaw)
    local = (points - np.array([pose.x, pose.y, 0.0])) @ rot
    angle = np.arctan2(local[:, 0], local[:, 1])  # 0 at the front, seam at the back
    col = (angle + np.pi) * TEXTURE_RADIUS_M * texels_per_m
    row = (pose.shape.height - local[:, 2]) * texels_per_m
    return col, row


def person_texture(pose: PersonPose, texels_per_m: float) -> np.ndarray:
    """Clothing map (rows from the top of the head down, columns around the body), uint8 RGB."""
    rng = np.random.default_rng([pose.appearance_seed, 7])
    sh = pose.shape
    w = int(np.ceil(2 * np.pi * TEXTURE_RADIUS_M * texels_per_m))
    h = int(np.ceil(sh.height * texels_per_m)) + 2
    head_end = int(2 * sh.head_radius * texels_per_m)
    hip = int(0.5 * sh.height * texels_per_m)
    bands = [(0, head_end, rng.uniform([150, 100, 70], [230, 180, 150])),  # skin
             (head_end, h - hip, rng.uniform(30, 230, 3)),  # shirt
             (h - hip, h, rng.uniform(20, 160, 3))]  # trousers
    tex = np.zeros((h, w, 3), np.uint8)
    for r0, r1, colour in bands:
        tex[r0:r1] = procedural_texture(r1 - r0, w, rng, base_colour=colour, max_radius=24.0)
    return tex
