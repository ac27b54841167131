"""Build the text-graph config OpenCV's TensorFlow importer needs for an SSD frozen graph.

OpenCV cannot run the TF Object Detection API's pre/post-processing (while loops, TensorArrays,
NMS). Its importer instead takes a pruned text graph, with the network body kept by node name (the
weights are read from the binary `.pb`), and the post-processing replaced by its own `PriorBox` and
`DetectionOutput` layers. This is the logic of OpenCV's `samples/dnn/tf_text_graph_ssd.py`, written
for the single-class SSDLite-MobileNetV2 graph used here, without OpenCV's sample files.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
import tempfile
from pathlib import Path
from typing import Union

import cv2
from pydantic import BaseModel, Field

GENERATOR_VERSION = "1"

# A parsed protobuf text message: an ordered list of (field, value); a value is the raw scalar
# token (quotes kept, so writing it back is exact) or a nested message.
Message = list[tuple[str, Union[str, "Message"]]]

_KEEP_OPS = frozenset(
    {
        "Conv2D", "BiasAdd", "Add", "AddV2", "Relu", "Relu6", "Placeholder", "FusedBatchNorm",
        "FusedBatchNormV3", "DepthwiseConv2dNative", "ConcatV2", "Mul", "MaxPool", "AvgPool",
        "Identity", "Sub", "ResizeNearestNeighbor", "Pad", "Mean",
    }
)  # fmt: skip
_PREFIXES_TO_REMOVE = ("MultipleGridAnchorGenerator/", "Concatenate/", "Postprocessor/", "Preprocessor/map")
# Attributes OpenCV's importer does not read (mirrors the OpenCV sample).
_UNUSED_ATTRS = frozenset(
    {"T", "Tshape", "N", "Tidx", "Tdim", "use_cudnn_on_gpu", "Index", "Tperm", "is_training", "Tpaddings"}
)
_TOKEN = re.compile(r'"(?:[^"\\]|\\.)*"|[{}:]|[^\s{}:"]+')


class SsdGraphSpec(BaseModel):
    """What the generator must know about the trained SSD (the model's pipeline config)."""

    num_classes: int = 1
    image_width: int = 300
    image_height: int = 300
    num_layers: int = 6
    min_scale: float = 0.2
    max_scale: float = 0.95
    aspect_ratios: list[float] = Field(default_factory=lambda: [1.0, 2.0, 0.5, 3.0, 0.3333])
    reduce_boxes_in_lowest_layer: bool = True
    # faster_rcnn_box_coder of the standard SSD configs
    x_scale: float = 10.0
    y_scale: float = 10.0
    width_scale: float = 5.0
    height_scale: float = 5.0
    nms_threshold: float = 0.6
    confidence_floor: float = 0.01  # scores below never leave the graph; the real threshold is applied later
    top_k: int = 100
    keep_top_k: int = 100


class _Node:
    def __init__(self, name: str, op: str, inputs: list[str], attrs: list[tuple[str, Message]]) -> None:
        self.name = name
        self.op = op
        self.inputs = inputs
        self.attrs = attrs  # (key, AttrValue message)

    def attr(self, key: str) -> Message | None:
        return next((value for k, value in self.attrs if k == key), None)

    def set_attr(self, key: str, value: Message) -> None:
        self.attrs = [(k, v) for k, v in self.attrs if k != key] + [(key, value)]


# ---- text format ------------------------------------------------------------------------------


def _parse_message(tokens: list[str], i: int = 0) -> tuple[Message, int]:
    fields: Message = []
    while i < len(tokens):
        key = tokens[i]
        if key == "}":
            return fields, i + 1
        if tokens[i + 1] == ":":
            fields.append((key, tokens[i + 2]))
            i += 3
        elif tokens[i + 1] == "{":
            sub, i = _parse_message(tokens, i + 2)
            fields.append((key, sub))
        else:
            raise ValueError(f"unexpected token {tokens[i + 1]!r} after {key!r}")
    return fields, i


def _unquote(token: str) -> str:
    return bytes(token[1:-1], "utf-8").decode("unicode_escape")


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _nodes_from_text(text: str) -> list[_Node]:
    fields, _ = _parse_message(_TOKEN.findall(text))
    nodes = []
    for key, body in fields:
        if key != "node" or isinstance(body, str):
            continue
        name = op = ""
        inputs: list[str] = []
        attrs: list[tuple[str, Message]] = []
        for field, value in body:
            if field == "name" and isinstance(value, str):
                name = _unquote(value)
            elif field == "op" and isinstance(value, str):
                op = _unquote(value)
            elif field == "input" and isinstance(value, str):
                inputs.append(_unquote(value))
            elif field == "attr" and not isinstance(value, str):
                attr = dict(value)
                attrs.append((_unquote(str(attr["key"])), attr["value"]))  # type: ignore[arg-type]
        nodes.append(_Node(name, op, inputs, attrs))
    return nodes


def _write_message(message: Message, indent: int, out: list[str]) -> None:
    pad = "  " * indent
    for key, value in message:
        if isinstance(value, str):
            out.append(f"{pad}{key}: {value}")
        else:
            out.append(f"{pad}{key} {{")
            _write_message(value, indent + 1, out)
            out.append(f"{pad}}}")


def _nodes_to_text(nodes: list[_Node]) -> str:
    out: list[str] = []
    for node in nodes:
        body: Message = [("name", _quote(node.name)), ("op", _quote(node.op))]
        body += [("input", _quote(i)) for i in node.inputs]
        body += [("attr", [("key", _quote(k)), ("value", v)]) for k, v in node.attrs]
        _write_message([("node", body)], 0, out)
    return "\n".join(out) + "\n"


# ---- attribute values -------------------------------------------------------------------------


def _scalar(value: bool | int | float | str) -> Message:
    if isinstance(value, bool):
        return [("b", "true" if value else "false")]
    if isinstance(value, int):
        return [("i", str(value))]
    if isinstance(value, float):
        return [("f", repr(value))]
    return [("s", _quote(value))]


def _tensor(values: list[float] | list[int]) -> Message:
    is_float = all(isinstance(v, float) for v in values)
    dtype, field = ("DT_FLOAT", "float_val") if is_float else ("DT_INT32", "int_val")
    body: Message = [("dtype", dtype), ("tensor_shape", [("dim", [("size", str(len(values)))])])]
    body += [(field, repr(v)) for v in values]
    return [("tensor", body)]


def _const(name: str, values: list[int]) -> _Node:
    return _Node(name, "Const", [], [("value", _tensor(values))])


# ---- graph surgery ----------------------------------------------------------------------------


def _prune(nodes: list[_Node]) -> list[_Node]:
    """Drop Identity nodes, the TF pre/post-processing and attributes OpenCV does not use.

    Inputs naming a removed Const stay: OpenCV reads those weights from the binary graph.
    """
    identity_of = {n.name: n.inputs[0] for n in nodes if n.op in ("Identity", "IdentityN") and n.inputs}

    def resolve(name: str) -> str:
        while name in identity_of:
            name = identity_of[name]
        return name

    removed_non_const: set[str] = set()
    kept: list[_Node] = []
    for node in nodes:
        if node.op in ("Identity", "IdentityN"):
            continue
        if node.op not in _KEEP_OPS or node.name.startswith(_PREFIXES_TO_REMOVE):
            if node.op != "Const":
                removed_non_const.add(node.name)
            continue
        kept.append(node)
    for node in kept:
        node.inputs = [resolve(i) for i in node.inputs if not i.startswith("^")]
        node.inputs = [i for i in node.inputs if i not in removed_non_const]
        node.attrs = [(k, v) for k, v in node.attrs if k not in _UNUSED_ATTRS]
    return kept


def _connect_input(nodes: list[_Node], spec: SsdGraphSpec) -> None:
    """Feed the image placeholder straight into the first op after the removed resize loop."""
    placeholder = next(n for n in nodes if n.op == "Placeholder")
    placeholder.set_attr(
        "shape",
        [("shape", [("dim", [("size", str(s))]) for s in (-1, spec.image_height, spec.image_width, 3)])],
    )
    produced = {n.name for n in nodes}
    consumers: dict[str, list[_Node]] = {}
    for node in nodes:
        for i in node.inputs:
            consumers.setdefault(i, []).append(node)

    def feeds_backbone(node: _Node) -> bool:
        seen, todo = set(), [node]
        while todo:
            current = todo.pop()
            if current.name.startswith("FeatureExtractor/"):
                return True
            if current.name not in seen:
                seen.add(current.name)
                todo += consumers.get(current.name, [])
        return False

    # The entry is the op left with no input from another kept op (only Consts) that leads into the
    # backbone; post-processing leftovers also look like entries but feed nothing the head uses.
    entries = [
        n for n in nodes
        if n is not placeholder and not any(i in produced for i in n.inputs) and feeds_backbone(n)
    ]
    if len(entries) != 1:
        raise ValueError(f"SSD graph: expected one entry op after the preprocessor, found {[n.name for n in entries]}")
    entries[0].inputs = [placeholder.name] + entries[0].inputs


def _prior_sizes(spec: SsdGraphSpec, layer: int) -> tuple[list[float], list[float]]:
    """Anchor widths/heights in pixels of one feature layer (TF's SsdAnchorGenerator)."""
    n = spec.num_layers
    scales = [spec.min_scale + (spec.max_scale - spec.min_scale) * i / (n - 1) for i in range(n)] + [1.0]
    if layer == 0 and spec.reduce_boxes_in_lowest_layer:
        widths = [0.1, spec.min_scale * math.sqrt(2.0), spec.min_scale * math.sqrt(0.5)]
        heights = [0.1, spec.min_scale / math.sqrt(2.0), spec.min_scale / math.sqrt(0.5)]
    else:
        widths = [scales[layer] * math.sqrt(ar) for ar in spec.aspect_ratios]
        heights = [scales[layer] / math.sqrt(ar) for ar in spec.aspect_ratios]
        interpolated = math.sqrt(scales[layer] * scales[layer + 1])
        widths.append(interpolated)
        heights.append(interpolated)
    return [w * spec.image_width for w in widths], [h * spec.image_height for h in heights]


def _add_detection_head(nodes: list[_Node], spec: SsdGraphSpec, image_name: str) -> None:
    by_name = {n.name: n for n in nodes}
    nodes += [_const("concat/axis_flatten", [-1]), _const("PriorBox/concat/axis", [-2])]
    for label in ("ClassPredictor", "BoxEncodingPredictor"):
        flat = []
        for i in range(spec.num_layers):
            source = f"BoxPredictor_{i}/{label}/BiasAdd"
            if source not in by_name:
                raise ValueError(f"SSD graph: expected node {source!r} is missing")
            nodes.append(_Node(source + "/Flatten", "Flatten", [source], []))
            flat.append(source + "/Flatten")
        nodes.append(_Node(f"{label}/concat", "ConcatV2", flat + ["concat/axis_flatten"], []))

    for i in range(spec.num_layers):
        by_name[f"BoxPredictor_{i}/BoxEncodingPredictor/Conv2D"].set_attr("loc_pred_transposed", _scalar(True))

    variance = [1.0 / spec.x_scale, 1.0 / spec.y_scale, 1.0 / spec.width_scale, 1.0 / spec.height_scale]
    priors = []
    for i in range(spec.num_layers):
        widths, heights = _prior_sizes(spec, i)
        attrs = [
            ("flip", _scalar(False)),
            ("clip", _scalar(False)),
            ("width", _tensor(widths)),
            ("height", _tensor(heights)),
            ("variance", _tensor(variance)),
        ]
        nodes.append(_Node(f"PriorBox_{i}", "PriorBox", [f"BoxPredictor_{i}/BoxEncodingPredictor/BiasAdd", image_name], attrs))
        priors.append(f"PriorBox_{i}")
    nodes.append(_Node("PriorBox/concat", "ConcatV2", priors + ["concat/axis_flatten"], []))

    nodes.append(_const("ClassPredictor/concat3d/shape", [0, -1, spec.num_classes + 1]))
    nodes.append(_Node("ClassPredictor/concat3d", "Reshape", ["ClassPredictor/concat", "ClassPredictor/concat3d/shape"], []))
    nodes.append(_Node("ClassPredictor/concat/sigmoid", "Sigmoid", ["ClassPredictor/concat3d"], []))
    nodes.append(_Node("ClassPredictor/concat/sigmoid/Flatten", "Flatten", ["ClassPredictor/concat/sigmoid"], []))
    detection_attrs = [
        ("num_classes", _scalar(spec.num_classes + 1)),
        ("share_location", _scalar(True)),
        ("background_label_id", _scalar(0)),
        ("nms_threshold", _scalar(float(spec.nms_threshold))),
        ("confidence_threshold", _scalar(float(spec.confidence_floor))),
        ("top_k", _scalar(spec.top_k)),
        ("keep_top_k", _scalar(spec.keep_top_k)),
        ("code_type", _scalar("CENTER_SIZE")),
    ]
    inputs = ["BoxEncodingPredictor/concat", "ClassPredictor/concat/sigmoid/Flatten", "PriorBox/concat"]
    nodes.append(_Node("detection_out", "DetectionOutput", inputs, detection_attrs))


def _drop_unconnected(nodes: list[_Node], output: str) -> list[_Node]:
    while True:
        consumed = {i for n in nodes for i in n.inputs}
        remaining = [n for n in nodes if n.name in consumed or n.name == output]
        if len(remaining) == len(nodes):
            return remaining
        nodes = remaining


def _topological(nodes: list[_Node]) -> list[_Node]:
    by_name = {n.name: n for n in nodes}
    ordered: list[_Node] = []
    state: dict[str, int] = {}
    for root in nodes:
        stack = [(root, False)]
        while stack:
            node, done = stack.pop()
            if done:
                state[node.name] = 2
                ordered.append(node)
                continue
            if state.get(node.name):
                continue
            state[node.name] = 1
            stack.append((node, True))
            stack += [(by_name[i], False) for i in reversed(node.inputs) if i in by_name and not state.get(i)]
    return ordered


def build_ssd_text_graph(frozen_graph: Path, spec: SsdGraphSpec) -> str:
    """The text graph for `cv2.dnn.readNetFromTensorflow(frozen_graph, <this text>)`."""
    with tempfile.TemporaryDirectory(prefix="sitcoms3d-ssd-") as tmp:
        dump = Path(tmp) / "graph.pbtxt"
        cv2.dnn.writeTextGraph(str(frozen_graph), str(dump))  # structure only: tensors are elided
        nodes = _nodes_from_text(dump.read_text())
    nodes = _prune(nodes)
    _connect_input(nodes, spec)
    image_name = next(n.name for n in nodes if n.op == "Placeholder")
    _add_detection_head(nodes, spec, image_name)
    nodes = _drop_unconnected(nodes, "detection_out")
    return _nodes_to_text(_topological(nodes))


def cached_ssd_text_graph(frozen_graph: Path, spec: SsdGraphSpec, cache_dir: Path) -> Path:
    """Generate the text graph once per (model bytes, spec, generator version) and reuse the file."""
    digest = hashlib.sha256()
    digest.update(frozen_graph.read_bytes())
    digest.update(spec.model_dump_json().encode())
    digest.update(GENERATOR_VERSION.encode())
    target = cache_dir / f"ssd_{digest.hexdigest()[:24]}.pbtxt"
    if target.is_file():
        return target
    cache_dir.mkdir(parents=True, exist_ok=True)
    text = build_ssd_text_graph(frozen_graph, spec)
    # Write then rename, so concurrent workers never read a half-written file.
    fd, tmp_name = tempfile.mkstemp(dir=cache_dir, suffix=".tmp")
    with os.fdopen(fd, "w") as handle:
        handle.write(text)
    os.replace(tmp_name, target)
    return target
