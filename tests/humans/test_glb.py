"""The GLB writer, read back by an independent minimal reader (below) that checks the container."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from services.humans import exports
from shared.geometry.glb import glb_bytes, vertex_normals

COMPONENTS = {5126: np.dtype("<f4"), 5125: np.dtype("<u4"), 5121: np.dtype("u1")}
WIDTH = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}


def read_glb(data: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """(glTF JSON, arrays of the first primitive: attribute names and "indices"), checking the GLB
    container: header, chunk types, lengths and 4-byte alignment, accessor bounds."""
    magic, version, total = struct.unpack_from("<III", data, 0)
    assert magic == 0x46546C67 and version == 2 and total == len(data) and total % 4 == 0
    json_len, json_type = struct.unpack_from("<II", data, 12)
    assert json_type == 0x4E4F534A and json_len % 4 == 0
    doc = json.loads(data[20 : 20 + json_len].decode())
    bin_at = 20 + json_len
    bin_len, bin_type = struct.unpack_from("<II", data, bin_at)
    assert bin_type == 0x004E4942 and bin_len % 4 == 0 and bin_at + 8 + bin_len == total
    blob = data[bin_at + 8 :]
    assert doc["asset"]["version"] == "2.0" and doc["buffers"] == [{"byteLength": bin_len}]
    prim = doc["meshes"][doc["nodes"][doc["scenes"][doc["scene"]]["nodes"][0]]["mesh"]]["primitives"][0]
    assert prim.get("mode", 4) == 4
    out = {}
    for name, index in [*prim["attributes"].items(), ("indices", prim["indices"])]:
        acc = doc["accessors"][index]
        view = doc["bufferViews"][acc["bufferView"]]
        dtype, width = COMPONENTS[acc["componentType"]], WIDTH[acc["type"]]
        offset = view["byteOffset"] + acc.get("byteOffset", 0)
        assert offset % 4 == 0 and view["byteOffset"] + view["byteLength"] <= bin_len
        assert view["byteLength"] == acc["count"] * width * dtype.itemsize
        arr = np.frombuffer(blob, dtype, acc["count"] * width, offset)
        out[name] = arr.reshape(acc["count"], width) if width > 1 else arr
    pos_acc = doc["accessors"][prim["attributes"]["POSITION"]]
    assert np.array_equal(np.array(pos_acc["min"], "<f4"), out["POSITION"].min(0))
    assert np.array_equal(np.array(pos_acc["max"], "<f4"), out["POSITION"].max(0))
    return doc, out


def test_positions_and_indices_round_trip_exactly():
    rng = np.random.default_rng(0)
    pos = rng.normal(0, 1, (7, 3)).astype(np.float32)
    faces = rng.integers(0, 7, (5, 3))
    doc, arrays = read_glb(glb_bytes(pos, faces, name="body"))
    assert np.array_equal(arrays["POSITION"], pos) and np.array_equal(arrays["indices"], faces.reshape(-1))
    assert set(arrays) == {"POSITION", "indices"} and doc["meshes"][0]["name"] == "body"
    pos_acc = doc["accessors"][0]
    assert pos_acc["count"] == 7 and pos_acc["min"] == pos.min(0).tolist() and pos_acc["max"] == pos.max(0).tolist()
    assert doc["accessors"][-1]["count"] == 15 and doc["bufferViews"][-1]["target"] == 34963


def test_normals_and_colors_with_unaligned_sizes():
    # 5 vertices of uint8 RGB (15 bytes): padded to RGBA and to the 4-byte grid before the indices.
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [0, 0, 1]], np.float64)
    faces = np.array([[0, 1, 2], [1, 3, 2], [0, 2, 4]], np.uint32)
    normals = vertex_normals(pos, faces)
    rgb = np.arange(15, dtype=np.uint8).reshape(5, 3)
    doc, arrays = read_glb(glb_bytes(pos, faces, normals=normals, colors=rgb))
    assert np.array_equal(arrays["NORMAL"], normals.astype(np.float32))
    assert np.array_equal(arrays["COLOR_0"][:, :3], rgb) and (arrays["COLOR_0"][:, 3] == 255).all()
    assert doc["accessors"][2]["normalized"] is True
    assert np.array_equal(arrays["indices"], faces.reshape(-1))
    assert np.allclose(normals[3], [0, 0, 1]) and np.allclose(np.linalg.norm(normals, axis=1), 1)
    _, floats = read_glb(glb_bytes(pos, faces, colors=np.full((5, 4), 0.25)))
    assert np.array_equal(floats["COLOR_0"], np.full((5, 4), 0.25, np.float32))


@pytest.mark.parametrize("positions, faces, message", [
    (np.zeros((0, 3)), np.zeros((0, 3), int), "non-empty finite"),
    (np.array([[0, 0, np.nan]] * 3), np.array([[0, 1, 2]]), "non-empty finite"),
    (np.zeros((3, 3)), np.array([[0, 1, 3]]), r"face indices must lie in \[0, 3\)"),
    (np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]]), "integer"),
])
def test_invalid_meshes_are_refused(positions, faces, message):
    with pytest.raises(ValueError, match=message):
        glb_bytes(positions, faces)


def test_body_mesh_export():
    rng = np.random.default_rng(1)
    verts = rng.normal(0, 0.3, (50, 3))
    faces = rng.integers(0, 50, (80, 3))
    _, arrays = read_glb(exports.glb_bytes(verts, faces))
    assert np.array_equal(arrays["POSITION"], verts.astype(np.float32)) and "NORMAL" in arrays
