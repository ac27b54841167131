"""Reads the vertex positions of a PLY point cloud (binary little-endian or ASCII, as COLMAP writes them)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1",
          "char": "i1", "int8": "i1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
          "int32": "<i4", "uint32": "<u4"}


def read_ply_points(path: Path) -> np.ndarray:
    data = Path(path).read_bytes()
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
    if count == 0:
        return np.zeros((0, 3))
    if fmt == "ascii":
        rows = np.loadtxt(data[end:].decode().splitlines()[:count], ndmin=2)
        names = [p[0] for p in props]
        return rows[:, [names.index(c) for c in ("x", "y", "z")]].astype(float)
    arr = np.frombuffer(data, dtype=np.dtype(props), count=count, offset=end)
    return np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(float)
