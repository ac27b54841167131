"""Parsers for precomputed detections (OpenPose JSON, COCO keypoint JSON) into the stored keypoint models
(shared/contracts/keypoints.py).

Policy for bad input: a file that cannot be read or is not the expected structure raises
`InputError`; a single bad detection inside a good file is skipped with a reason; a single bad joint
(non-finite, negative confidence) is dropped (confidence 0). A detection with fewer than
`min_joints` usable joints is skipped. Nothing here raises anything else on user data.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from services.humans import skeleton
from services.humans.keypoints.config import OpenPoseLayout, ParseConfig
from shared.contracts.boxes import Box
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints, SkippedDetection
from shared.errors import InputError




def make_person(
    xy_src: np.ndarray,
    conf_src: np.ndarray,
    table: tuple[int, ...],
    *,
    source: str,
    image: str | None,
    index: int,
    config: ParseConfig,
    box: Box | None = None,
) -> PersonKeypoints | SkippedDetection:
    """Map one detection to the skeleton, dropping bad joints; a SkippedDetection if too little is left."""
    xy_src = np.asarray(xy_src, dtype=float)
    conf_src = np.asarray(conf_src, dtype=float)
    bad = ~np.isfinite(xy_src).all(-1) | ~np.isfinite(conf_src) | (conf_src < 0)
    xy_src = np.where(bad[:, None], 0.0, xy_src)
    conf_src = np.where(bad, 0.0, np.clip(conf_src, 0.0, 1.0))
    xy, conf = skeleton.remap(xy_src, conf_src, table)
    conf = np.where(conf >= config.min_confidence, conf, 0.0)
    xy = np.where(conf[:, None] > 0, xy, 0.0)
    usable = int((conf > 0).sum())
    if usable < config.min_joints:
        why = "all joints have zero confidence" if usable == 0 else f"only {usable} usable joints"
        if bad.any():
            why += f" ({int(bad.sum())} non-finite or negative values dropped)"
        return SkippedDetection(image=image, index=index, reason=why)
    if box is None:
        box = Box.bounding(xy[conf >= config.min_confidence]).grown(config.box_margin)
    return PersonKeypoints(
        joints=xy.tolist(),
        confidence=conf.tolist(),
        box=box,
        score=float(conf[conf > 0].mean()),
        source=source,
        image=image,
        index=index,
    )


def _read_json(path: Path | str) -> Any:
    p = Path(path)
    if not p.is_file():
        raise InputError(f"keypoint file not found: {p}")
    try:
        return json.loads(p.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"keypoint file {p.name} is not valid JSON: {exc}") from exc


def _triplets(raw: Any, n: int) -> np.ndarray | None:
    try:
        arr = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        return None
    if arr.ndim != 1 or arr.size != 3 * n:
        return None
    return arr.reshape(n, 3)


_OPENPOSE_SIZES = {75: ("body25", "body25b"), 54: ("openpose_coco18",)}


def detect_openpose_layout(people: Sequence[np.ndarray]) -> str:
    """BODY_25 and BODY_25B both have 25 joints: tell them apart by geometry.

    BODY_25 has a neck (1) between the shoulders (2, 5) and a mid-hip (8) between the hips (9, 12);
    BODY_25B has its eyes (1, 2) beside the nose (0) and its upper neck (17) between the shoulders
    (5, 6). The layout whose relations hold better over all people wins; ties go to BODY_25.
    """
    def gap(k: np.ndarray, a: int, b: int, c: int | None = None) -> float | None:
        pts = [a, b] if c is None else [a, b, c]
        if np.any(k[pts, 2] <= 0) or not np.all(np.isfinite(k[pts])):
            return None
        target = k[b, :2] if c is None else 0.5 * (k[b, :2] + k[c, :2])
        return float(np.linalg.norm(k[a, :2] - target))

    score = {"body25": [], "body25b": []}
    for k in people:
        valid = k[:, 2] > 0
        if valid.sum() < 4:
            continue
        span = float(np.ptp(k[valid, :2], axis=0).max()) or 1.0
        for layout, rels in (
            ("body25", [(1, 2, 5), (8, 9, 12)]),
            ("body25b", [(17, 5, 6), (1, 0, None), (2, 0, None)]),
        ):
            for a, b, c in rels:
                g = gap(k, a, b, c)
                if g is not None:
                    score[layout].append(g / span)
    if not score["body25b"]:
        return "body25"
    if not score["body25"]:
        return "body25b"
    return "body25b" if np.median(score["body25b"]) < np.median(score["body25"]) else "body25"


def parse_openpose(
    path: Path | str,
    layout: OpenPoseLayout = "auto",
    config: ParseConfig | None = None,
    image: str | None = None,
) -> KeypointFrame:
    """One OpenPose JSON file (`people[].pose_keypoints_2d`): BODY_25, BODY_25B or COCO-18."""
    config = config or ParseConfig()
    data = _read_json(path)
    name = image or Path(path).stem
    return parse_openpose_dict(data, layout=layout, config=config, image=name, origin=str(path))


def parse_openpose_dict(
    data: Any,
    layout: OpenPoseLayout = "auto",
    config: ParseConfig | None = None,
    image: str = "",
    origin: str = "<dict>",
) -> KeypointFrame:
    config = config or ParseConfig()
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise InputError(f"{origin}: not an OpenPose file (expected an object with a 'people' list)")
    frame = KeypointFrame(image=image)
    parsed: list[tuple[int, np.ndarray]] = []
    for i, person in enumerate(data["people"]):
        raw = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        if raw is None:
            frame.skipped.append(SkippedDetection(image=image, index=i, reason="no pose_keypoints_2d"))
            continue
        size = len(raw) if isinstance(raw, list) else -1
        layouts = _OPENPOSE_SIZES.get(size)
        if layouts is None or (layout != "auto" and layout not in layouts):
            want = "75 (BODY_25/BODY_25B) or 54 (COCO-18)" if layout == "auto" else f"{3 * skeleton.SOURCE_SIZES[layout]} ({layout})"
            frame.skipped.append(SkippedDetection(image=image, index=i, reason=f"pose_keypoints_2d has {size} values, expected {want}"))
            continue
        k = _triplets(raw, size // 3)
        if k is None:
            frame.skipped.append(SkippedDetection(image=image, index=i, reason="pose_keypoints_2d is not a list of numbers"))
            continue
        parsed.append((i, k))
    if not parsed:
        return frame
    chosen = layout
    if layout == "auto":
        n = parsed[0][1].shape[0]
        chosen = "openpose_coco18" if n == 18 else detect_openpose_layout([k for _, k in parsed if k.shape[0] == 25])
    for i, k in parsed:
        this = chosen if k.shape[0] == skeleton.SOURCE_SIZES[chosen] else ("openpose_coco18" if k.shape[0] == 18 else chosen)
        item = make_person(k[:, :2], k[:, 2], skeleton.SOURCE_TABLES[this], source=this, image=image, index=i, config=config)
        (frame.people if isinstance(item, PersonKeypoints) else frame.skipped).append(item)
    frame.skipped.sort(key=lambda s: s.index)
    return frame


def parse_openpose_folder(folder: Path | str, layout: OpenPoseLayout = "auto", config: ParseConfig | None = None) -> list[KeypointFrame]:
    """Every `*.json` of a folder, sorted by name (OpenPose writes one file per frame)."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(f"OpenPose folder not found: {root}")
    files = sorted(root.glob("*.json"))
    if not files:
        raise InputError(f"no OpenPose JSON files in {root}")
    return [parse_openpose(f, layout=layout, config=config) for f in files]


def parse_coco(path: Path | str, config: ParseConfig | None = None) -> list[KeypointFrame]:
    """COCO keypoint JSON: a dataset file (`images`, `annotations[].keypoints` with visibility flags)
    or a results list (`[{image_id, keypoints, score}]`, third values being scores). COCO-WholeBody
    `foot_kpts` fill the six foot joints when present."""
    data = _read_json(path)
    return parse_coco_dict(data, config=config, origin=str(path))


def parse_coco_dict(data: Any, config: ParseConfig | None = None, origin: str = "<dict>") -> list[KeypointFrame]:
    config = config or ParseConfig()
    if isinstance(data, list):
        annotations, images, flags = data, {}, False
    elif isinstance(data, dict) and isinstance(data.get("annotations"), list):
        annotations, flags = data["annotations"], True
        images = {}
        for im in data.get("images", []) or []:
            if isinstance(im, dict) and "id" in im:
                images[im["id"]] = str(im.get("file_name", im["id"]))
    else:
        raise InputError(f"{origin}: not a COCO keypoint file (expected 'annotations' or a results list)")
    frames: dict[str, KeypointFrame] = {str(v): KeypointFrame(image=str(v)) for v in images.values()}
    for i, ann in enumerate(annotations):
        if not isinstance(ann, dict):
            continue
        image_id = ann.get("image_id")
        name = images.get(image_id, str(image_id))
        frame = frames.setdefault(name, KeypointFrame(image=name))
        k = _triplets(ann.get("keypoints"), 17)
        if k is None:
            n = len(ann["keypoints"]) if isinstance(ann.get("keypoints"), list) else 0
            frame.skipped.append(SkippedDetection(image=name, index=i, reason=f"keypoints has {n} values, expected 51 (COCO-17)"))
            continue
        conf = _coco_conf(k[:, 2], flags, config)
        xy = k[:, :2]
        foot = _triplets(ann.get("foot_kpts"), 6) if ann.get("foot_kpts") is not None else None
        table = skeleton.FROM_COCO17
        if foot is not None:
            xy = np.concatenate([xy, foot[:, :2]])
            conf = np.concatenate([conf, _coco_conf(foot[:, 2], flags, config)])
            table = tuple(
                src if src >= 0 else (skeleton.FROM_WHOLEBODY_FOOT[j] + 17 if skeleton.FROM_WHOLEBODY_FOOT[j] >= 0 else -1)
                for j, src in enumerate(skeleton.FROM_COCO17)
            )
        box = None
        bbox = ann.get("bbox")
        if isinstance(bbox, list) and len(bbox) == 4:
            try:
                x, y, w, h = (float(v) for v in bbox)
                box = Box(x0=x, y0=y, x1=x + w, y1=y + h)
            except (TypeError, ValueError):
                box = None
        item = make_person(xy, conf, table, source="coco17", image=name, index=i, config=config, box=box)
        (frame.people if isinstance(item, PersonKeypoints) else frame.skipped).append(item)
    return list(frames.values())


def _coco_conf(v: np.ndarray, visibility_flags: bool, config: ParseConfig) -> np.ndarray:
    if not visibility_flags:
        return np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0)
    out = np.zeros_like(v)
    out[v == 2] = 1.0
    out[v == 1] = config.coco_occluded_confidence
    return out


def stack(people: Iterable[PersonKeypoints]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arrays for fitting: joints [N,23,2], confidence [N,23], scale [N]."""
    items = list(people)
    if not items:
        return np.zeros((0, skeleton.NUM_JOINTS, 2)), np.zeros((0, skeleton.NUM_JOINTS)), np.zeros(0)
    return (
        np.stack([p.xy() for p in items]),
        np.stack([p.conf() for p in items]),
        np.array([p.scale() for p in items]),
    )


def confident(person: PersonKeypoints, min_confidence: float, joints: Sequence[int] | None = None) -> PersonKeypoints:
    """The same detection with its joints (of `joints`; all when None) under `min_confidence` missing (confidence 0,
    pixels 0); as it is at 0."""
    if min_confidence <= 0:
        return person
    conf = person.conf()
    keep = conf >= min_confidence
    if joints is not None:
        keep |= ~np.isin(np.arange(len(conf)), list(joints))
    return person.model_copy(update={"joints": np.where(keep[:, None], person.xy(), 0.0).tolist(),
                                     "confidence": np.where(keep, conf, 0.0).tolist()})


def rescaled(person: PersonKeypoints, sx: float, sy: float) -> PersonKeypoints:
    """The same detection in an image resized by (sx, sy)."""
    xy = person.xy() * np.array([sx, sy])
    b = person.box
    box = Box(x0=b.x0 * sx, y0=b.y0 * sy, x1=b.x1 * sx, y1=b.y1 * sy)
    return person.model_copy(update={"joints": np.where(person.conf()[:, None] > 0, xy, 0.0).tolist(), "box": box})
