"""The triangle meshes edits cast rays at: built-in primitives, uploaded GLB/OBJ files, posed objects, and the
fitted bodies of a frame."""

from __future__ import annotations

import io

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from services.humans.body.interface import BodyModel
from services.humans.exports import mesh_vertices, metres_per_unit
from shared.contracts.editing import MeshObject, ObjectPose, PrimitiveObject
from shared.contracts.humans import PersonFit, WorldScale
from shared.errors import InputError

Mesh = tuple[np.ndarray, np.ndarray]  # vertices [V, 3] float, faces [F, 3] int


def primitive_mesh(obj: PrimitiveObject) -> Mesh:
    sx, sy, sz = obj.size
    if obj.shape == "box":
        m = trimesh.creation.box(extents=(sx, sy, sz))
    elif obj.shape == "sphere":
        m = trimesh.creation.icosphere(subdivisions=3, radius=sx / 2)
    else:
        m = trimesh.creation.cylinder(radius=sx / 2, height=sz, sections=48)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def mesh_from_bytes(data: bytes, file_type: str) -> Mesh:
    """The triangles of a GLB or OBJ file (every mesh of a scene, in the scene's frame); InputError if it holds none."""
    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=file_type, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types on garbage: all mean "not a mesh"
        raise InputError(f"the object is not a readable {file_type.upper()} mesh ({type(exc).__name__})") from None
    verts = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), float)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), np.int64)
    if len(verts) == 0 or len(faces) == 0 or faces.ndim != 2 or faces.shape[1] != 3:
        raise InputError(f"the {file_type.upper()} file holds no triangles")
    if not np.all(np.isfinite(verts)) or faces.min() < 0 or faces.max() >= len(verts):
        raise InputError(f"the {file_type.upper()} mesh has non-finite vertices or faces out of range")
    return verts, faces


def object_mesh(obj: PrimitiveObject | MeshObject) -> Mesh:
    return primitive_mesh(obj) if isinstance(obj, PrimitiveObject) else mesh_from_bytes(obj.data(), obj.format)


def world_units_per(pose: ObjectPose, world_scale: WorldScale | None) -> float:
    """World units per unit of the pose: 1 for "world", 1 / metres_per_unit for "m"."""
    if pose.unit == "world":
        return 1.0
    if world_scale is None:
        raise InputError('the pose is in metres (unit "m") but this episode has no world_scale in humans.json: '
                         'give the pose in world units (unit "world")')
    return 1.0 / world_scale.metres_per_unit


def posed_object(mesh: Mesh, pose: ObjectPose, world_scale: WorldScale | None = None) -> Mesh:
    """The mesh scaled, rotated and moved to its world pose."""
    k = world_units_per(pose, world_scale)
    R = Rotation.from_euler("xyz", pose.rotation_deg, degrees=True).as_matrix()
    with np.errstate(over="ignore", invalid="ignore"):
        verts = (mesh[0] * (pose.scale * k)) @ R.T + np.asarray(pose.position) * k
    if not np.all(np.isfinite(verts)):
        raise InputError("the pose puts the object at coordinates too large to represent: use a smaller position "
                         "or scale")
    return verts, mesh[1]


def body_meshes(body: BodyModel, fits: list[PersonFit], scale: WorldScale | None) -> list[Mesh]:
    """World meshes of fitted people (the body model's vertices and faces), in the world's unit: the metric bodies
    placed by humans.json's `world_scale`."""
    if not fits:
        return []
    faces = np.asarray(body.faces, np.int64)
    return [(v, faces) for v in mesh_vertices(body, fits, metres_per_unit(scale))]


def flat_colours(mesh: Mesh, rgb: tuple[int, int, int]) -> np.ndarray:
    return np.broadcast_to(np.asarray(rgb, float), (len(mesh[0]), 3)).copy()
