"""A minimal glTF 2.0 binary (GLB) writer: triangle meshes, each on its own node, optional perspective camera
nodes, one scene.

Layout: 12-byte header, a JSON chunk (padded with spaces) and a BIN chunk (padded with zeros), every
chunk and buffer view starting on a 4-byte boundary. Attributes: POSITION (float32, with the min/max
the spec requires), optional NORMAL (float32) and COLOR_0 (float32 RGB/RGBA in [0, 1], or uint8
stored as normalised RGBA); indices are uint32 triangles. Vertices are written as given: glTF viewers
take +Y as up and metres as the unit, the caller's frame is not changed.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass

import numpy as np

GLB_MAGIC = 0x46546C67  # b"glTF"
GLB_VERSION = 2
CHUNK_JSON = 0x4E4F534A  # b"JSON"
CHUNK_BIN = 0x004E4942  # b"BIN\0"

# glTF enums
FLOAT = 5126
UNSIGNED_BYTE = 5121
UNSIGNED_INT = 5125
ARRAY_BUFFER = 34962
ELEMENT_ARRAY_BUFFER = 34963
TRIANGLES = 4


def _pad(data: bytes, fill: bytes) -> bytes:
    return data + fill * (-len(data) % 4)


def _vertex_array(name: str, values: np.ndarray | None, n: int, widths: tuple[int, ...]) -> np.ndarray | None:
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.ndim != 2 or arr.shape[0] != n or arr.shape[1] not in widths:
        raise ValueError(f"{name} must be [{n}, {'|'.join(map(str, widths))}], got {arr.shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise ValueError(f"{name} has non-finite values")
    return arr


def _colors(colors: np.ndarray) -> tuple[np.ndarray, int, bool]:
    """(array to store, component type, normalized): uint8 becomes RGBA (vertex attributes must be
    4-byte aligned, which RGB bytes are not); floats stay float32 and must lie in [0, 1]."""
    if colors.dtype == np.uint8:
        if colors.shape[1] == 3:
            colors = np.concatenate([colors, np.full((len(colors), 1), 255, np.uint8)], 1)
        return np.ascontiguousarray(colors), UNSIGNED_BYTE, True
    if colors.dtype.kind != "f":
        raise ValueError(f"colors must be float in [0, 1] or uint8, got {colors.dtype}")
    c = colors.astype("<f4")
    if c.min() < 0.0 or c.max() > 1.0:
        raise ValueError("float colors must lie in [0, 1]")
    return np.ascontiguousarray(c), FLOAT, False


def vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Unit per-vertex normals [N,3]: face normals summed with area weights (counter-clockwise faces
    face outwards, glTF's winding); vertices on no face get +Z."""
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    face_n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])  # length = 2 x area
    n = np.zeros_like(p)
    for corner in range(3):
        np.add.at(n, f[:, corner], face_n)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(length > 1e-12, n / np.maximum(length, 1e-12), np.array([0.0, 0.0, 1.0]))


@dataclass
class GlbMesh:
    """One triangle mesh of a GLB: positions [N,3], faces [F,3] (vertex indices), optional per-vertex normals [N,3]
    and colors [N,3|4]."""

    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    colors: np.ndarray | None = None
    name: str | None = None


@dataclass
class GlbCamera:
    """A perspective camera node: `c2w` is rigid, in the file's frame, with glTF's camera axes (looks down -Z,
    +Y up: OpenGL's); `yfov` in radians, `aspect` width / height."""

    c2w: np.ndarray
    yfov: float
    aspect: float
    znear: float = 0.01
    name: str | None = None


def _mesh_parts(mesh: GlbMesh) -> list[tuple[bytes, dict, str | None]]:
    """(bytes, accessor fields, attribute name or None for the indices) of one mesh, validated."""
    pos = np.asarray(mesh.positions)
    if pos.ndim != 2 or pos.shape[1] != 3 or len(pos) == 0 or not np.isfinite(pos).all():
        raise ValueError(f"positions must be a non-empty finite [N, 3] array, got {pos.shape}")
    n = len(pos)
    tri = np.asarray(mesh.faces)
    if tri.ndim != 2 or tri.shape[1] != 3 or len(tri) == 0 or tri.dtype.kind not in "iu":
        raise ValueError(f"faces must be a non-empty integer [F, 3] array, got {tri.shape} {tri.dtype}")
    if tri.min() < 0 or tri.max() >= n:
        raise ValueError(f"face indices must lie in [0, {n})")
    nrm = _vertex_array("normals", mesh.normals, n, (3,))
    col = _vertex_array("colors", mesh.colors, n, (3, 4))

    pos32 = np.ascontiguousarray(pos, dtype="<f4")
    parts: list[tuple[bytes, dict, str | None]] = [
        (pos32.tobytes(), {"componentType": FLOAT, "count": n, "type": "VEC3",
                           "min": pos32.min(0).tolist(), "max": pos32.max(0).tolist()}, "POSITION"),
    ]
    if nrm is not None:
        parts.append((np.ascontiguousarray(nrm, dtype="<f4").tobytes(),
                      {"componentType": FLOAT, "count": n, "type": "VEC3"}, "NORMAL"))
    if col is not None:
        stored, ctype, normalized = _colors(col)
        fields = {"componentType": ctype, "count": n, "type": f"VEC{stored.shape[1]}"}
        if normalized:
            fields["normalized"] = True
        parts.append((stored.tobytes(), fields, "COLOR_0"))
    parts.append((np.ascontiguousarray(tri, dtype="<u4").reshape(-1).tobytes(),
                  {"componentType": UNSIGNED_INT, "count": int(tri.size), "type": "SCALAR"}, None))
    return parts


def _camera_node(cam: GlbCamera, index: int) -> tuple[dict, dict]:
    """(glTF camera, its node): the node's rotation as a unit quaternion (x, y, z, w) and its translation."""
    c2w = np.asarray(cam.c2w, dtype=float)
    rot = c2w[:3, :3]
    if c2w.shape != (4, 4) or not np.isfinite(c2w).all() or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6) \
            or np.linalg.det(rot) < 0:
        raise ValueError("a camera's c2w must be a finite rigid 4x4 (rotation and translation only)")
    if not (0.0 < cam.yfov < np.pi and cam.aspect > 0 and cam.znear > 0):
        raise ValueError("a camera needs 0 < yfov < pi, aspect > 0 and znear > 0")
    camera = {"type": "perspective", "perspective": {"yfov": float(cam.yfov), "aspectRatio": float(cam.aspect),
                                                       "znear": float(cam.znear)}}
    node: dict = {"camera": index, "rotation": _quaternion_xyzw(rot).tolist(), "translation": c2w[:3, 3].tolist()}
    if cam.name:
        camera["name"] = node["name"] = cam.name
    return camera, node


def _quaternion_xyzw(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method: the largest diagonal term first)."""
    m = np.asarray(rot, dtype=float)
    trace = np.trace(m)
    if trace > 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, (m[k, j] - m[j, k]) / s]
        q[i], q[j], q[k] = s / 4, (m[j, i] + m[i, j]) / s, (m[k, i] + m[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def scene_glb_bytes(meshes: list[GlbMesh], cameras: list[GlbCamera] | None = None, extras: dict | None = None) -> bytes:
    """GLB of several meshes (one node each, in order) and perspective camera nodes; `extras` (JSON) on the scene,
    e.g. its frame and unit."""
    if not meshes:
        raise ValueError("a GLB needs at least one mesh")
    blob = b""
    views, accessors, gl_meshes, nodes = [], [], [], []
    for m, mesh in enumerate(meshes):
        attributes: dict[str, int] = {}
        indices = -1
        for data, fields, attribute in _mesh_parts(mesh):
            target = ARRAY_BUFFER if attribute is not None else ELEMENT_ARRAY_BUFFER
            views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data), "target": target})
            accessors.append({"bufferView": len(views) - 1, **fields})
            if attribute is not None:
                attributes[attribute] = len(accessors) - 1
            else:
                indices = len(accessors) - 1
            blob = _pad(blob + data, b"\0")
        gl_mesh: dict = {"primitives": [{"attributes": attributes, "indices": indices, "mode": TRIANGLES}]}
        node: dict = {"mesh": m}
        if mesh.name:
            gl_mesh["name"] = node["name"] = mesh.name
        gl_meshes.append(gl_mesh)
        nodes.append(node)
    gl_cameras = []
    for c, cam in enumerate(cameras or []):
        camera, node = _camera_node(cam, c)
        gl_cameras.append(camera)
        nodes.append(node)
    scene: dict = {"nodes": list(range(len(nodes)))}
    if extras:
        scene["extras"] = extras
    doc = {
        "asset": {"version": "2.0", "generator": "sitcoms3d"},
        "scene": 0,
        "scenes": [scene],
        "nodes": nodes,
        "meshes": gl_meshes,
        **({"cameras": gl_cameras} if gl_cameras else {}),
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    json_chunk = _pad(json.dumps(doc, separators=(",", ":")).encode(), b" ")
    total = 12 + 8 + len(json_chunk) + 8 + len(blob)
    return b"".join([
        struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
        struct.pack("<II", len(json_chunk), CHUNK_JSON), json_chunk,
        struct.pack("<II", len(blob), CHUNK_BIN), blob,
    ])


def glb_bytes(
    positions: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    colors: np.ndarray | None = None,
    name: str | None = None,
    extras: dict | None = None,
) -> bytes:
    """GLB of one triangle mesh (`GlbMesh`'s fields); `extras` (JSON) on the scene, e.g. its frame and unit."""
    return scene_glb_bytes([GlbMesh(positions, faces, normals, colors, name)], extras=extras)
