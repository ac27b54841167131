"""PLY point clouds: reads vertex positions and colours (binary little-endian or ASCII, as COLMAP writes them),
writes coloured points."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1",
          "char": "i1", "int8": "i1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
          "int32": "<i4", "uint32": "<u4"}


def read_ply_points(path: Path) -> np.ndarray:
    return read_ply_vertices(path)[0]


def read_ply_vertices(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Vertex positions [N, 3] and, where the file has red/green/blue, uint8 colours [N, 3]."""
    return ply_vertices(Path(path).read_bytes())


def ply_vertices(data: bytes) -> tuple[np.ndarray, np.ndarray | None]:
    """`read_ply_vertices` of a PLY file's bytes."""
    end = data.index(b"end_header") + len(b"end_header")
    end = data.index(b"\n", end) + 1
    header = data[:end].decode("ascii", errors="replace").splitlines()
    fmt = next(line.split()[1] for line in header if line.startswith("format"))
    count, props, in_vertex = 0, [], False
    for line in header:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            if in_vertex:
                count = int(parts[2])
        elif parts[:1] == ["property"] and in_vertex:
            props.append((parts[-1], _TYPES[parts[1]]))
    names = [p[0] for p in props]
    rgb = ("red", "green", "blue")
    has_colors = all(c in names for c in rgb)
    if count == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint8) if has_colors else None
    if fmt == "ascii":
        rows = np.loadtxt(data[end:].decode().splitlines()[:count], ndmin=2)
        points = rows[:, [names.index(c) for c in ("x", "y", "z")]].astype(float)
        colors = rows[:, [names.index(c) for c in rgb]].astype(np.uint8) if has_colors else None
        return points, colors
    arr = np.frombuffer(data, dtype=np.dtype(props), count=count, offset=end)
    points = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(float)
    colors = np.stack([arr[c] for c in rgb], axis=1).astype(np.uint8) if has_colors else None
    return points, colors


def point_ply_bytes(points: np.ndarray, colors: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY of a coloured point cloud (float x, y, z; uchar red, green, blue)."""
    n = len(points)
    colors = np.full((n, 3), 255, np.uint8) if colors is None else np.asarray(colors, np.uint8)
    rec = np.empty(n, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"),
                             ("blue", "u1")])
    for i, c in enumerate("xyz"):
        rec[c] = points[:, i]
    for i, c in enumerate(("red", "green", "blue")):
        rec[c] = colors[:, i]
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    return header.encode("ascii") + rec.tobytes()
