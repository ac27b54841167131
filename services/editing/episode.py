"""An edit on an episode's artifacts: what one frame holds (camera, image, person mask, fitted people), the
appearance to fill it with, and the edit itself. Used by the HTTP API and the command line alike; the NeRF
renderer and the body model come from the caller (each caches them its own way)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from services.editing.insertion import insert_object
from services.editing.layers import SetRenderer, shrink_mask
from services.editing.meshes import Mesh, body_meshes, object_mesh, posed_object
from services.editing.removal import (
    PersonOutline,
    SourceView,
    boxes_mask,
    remove_person,
    viewpoint_order,
)
from services.humans.body.interface import BodyModel
from services.ingest.config import IngestConfig
from services.sfm.ply import ply_vertices
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.editing import (
    EditRequest,
    InsertObject,
    RemovalFill,
    RemovePerson,
)
from shared.contracts.frames import FrameIndex
from shared.contracts.humans import HumansFile, PersonFit, WorldScale
from shared.errors import (
    ErrorCode,
    InputError,
    MissingArtifact,
    Sitcoms3dError,
)
from shared.store.base import ObjectNotFound, ObjectStore
from shared.synthetic.render import PinholeCamera

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameScene:
    """One registered frame with what edits need from it."""

    frame: CameraFrame
    cameras: CamerasFile  # the episode's cameras.json, read once per edit
    camera: PinholeCamera
    image: np.ndarray  # uint8 RGB
    person_mask: np.ndarray | None  # bool: every person of the frame (the ingest's mask), if there is one
    people: list[PersonFit]
    world_scale: WorldScale | None
    body_model: str  # humans.json's body_model
    mask_dilation_px: int  # how far the ingest grew `person_mask` past the people
    store: ObjectStore  # the episode's artifacts: other frames' pixels and masks for a removal
    mask_names: dict[str, str]  # image_name -> its person mask under masks/ (frames.json)
    humans: HumansFile | None = None  # every frame's fitted people: their boxes, where a source's mask missed one
    mask_dilations: dict[str, int] | None = None  # image_name -> how far the ingest grew its mask (frames.json)


def read_humans(store: ObjectStore) -> HumansFile:
    try:
        return store.get_model(keys.HUMANS, HumansFile)
    except ObjectNotFound:
        raise MissingArtifact("the fitted people are not available yet: run the humans stage first") from None


def read_cameras(store: ObjectStore) -> CamerasFile:
    try:
        return store.get_model(keys.CAMERAS, CamerasFile)
    except ObjectNotFound:
        raise MissingArtifact("cameras.json is not available yet: run the sfm stage first") from None


def frame_people(humans: HumansFile, image_name: str) -> list[PersonFit]:
    found = humans.frame(image_name)
    if found is None:
        raise Sitcoms3dError(f"humans.json has no frame {image_name!r}", ErrorCode.NOT_FOUND)
    if not found.calibrated:
        raise InputError(f"frame {image_name!r} has no registered camera: its people are not in the world")
    return found.people


def _read_image(store: ObjectStore, key: str, flags: int) -> np.ndarray | None:
    try:
        data = store.get_bytes(key)
    except ObjectNotFound:
        return None
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def frame_scene(store: ObjectStore, image_name: str) -> FrameScene:
    """The frame's camera, image, person mask and fitted people; typed errors for what is missing or unknown."""
    cameras = read_cameras(store)
    frame = cameras.by_name().get(image_name)
    if frame is None:
        raise Sitcoms3dError(f"cameras.json has no frame {image_name!r}", ErrorCode.NOT_FOUND)
    if not frame.registered:
        raise InputError(f"frame {image_name!r} has no registered camera: it cannot be edited in 3D")
    humans = read_humans(store)
    people = frame_people(humans, image_name)
    rgb = _source_image(store, keys.FRAMES_PREFIX + image_name)
    records = store.get_model(keys.FRAMES_INDEX, FrameIndex).frames if store.exists(keys.FRAMES_INDEX) else []
    mask_names = {f.image_name: f.mask_name for f in records if f.mask_name}
    person_mask = _read_mask(store, mask_names.get(image_name), rgb.shape[:2])
    dilations = {f.image_name: f.mask_dilation_px for f in records if f.mask_dilation_px is not None}
    dilation = mask_dilation(dilations, image_name, rgb.shape[1], rgb.shape[0])
    return FrameScene(frame=frame, cameras=cameras, camera=PinholeCamera.from_frame(frame),
                      image=rgb, person_mask=person_mask, people=people,
                      world_scale=humans.world_scale, body_model=humans.body_model, mask_dilation_px=dilation,
                      store=store, mask_names=mask_names, humans=humans, mask_dilations=dilations)


def mask_dilation(dilations: dict[str, int] | None, image_name: str, width: int, height: int) -> int:
    """How far the ingest grew a frame's person mask: as frames.json records it, else (a frames.json from before it
    was recorded) the ingest's default for the frame's size."""
    found = (dilations or {}).get(image_name)
    return IngestConfig().masker_config().dilation_for(width, height) if found is None else found


def _read_mask(store: ObjectStore, mask_name: str | None, shape: tuple[int, int]) -> np.ndarray | None:
    mask = None if mask_name is None else _read_image(store, keys.MASKS_PREFIX + mask_name, cv2.IMREAD_GRAYSCALE)
    return None if mask is None or mask.shape != shape else mask > 127


def source_views(scene: FrameScene, point: np.ndarray, fill: RemovalFill) -> list[SourceView]:
    """The other registered frames that have `point` (world) in front of them, the nearest viewpoints first, at most
    `fill.candidate_frames`; a frame without a person mask is left out (where its people are is unknown). Masks are
    read when a source is tried (`SourceView.person`)."""
    if fill.source_frames == 0:
        return []
    missed = missed_frames(scene.cameras, scene.humans) if fill.source_missed_frames else set()
    frames = [f for f in scene.cameras.registered()
              if f.image_name != scene.frame.image_name and f.image_name in scene.mask_names
              and f.image_name not in missed]
    cameras = [PinholeCamera.from_frame(f) for f in frames]
    order = viewpoint_order(scene.camera, point, cameras, [f.shot == scene.frame.shot for f in frames])
    views = []
    for i in order[: fill.candidate_frames]:
        f = frames[i]
        key, mask = keys.FRAMES_PREFIX + f.image_name, scene.mask_names[f.image_name]
        shape = (f.height, f.width)
        boxes = source_boxes(scene.humans, f.image_name) if fill.source_boxes else []
        absent = absent_track_boxes(scene.cameras, scene.humans, f.image_name) if fill.source_absent_tracks else []
        grown = mask_dilation(scene.mask_dilations, f.image_name, f.width, f.height) if fill.source_mask == "segmented" else 0
        views.append(SourceView(camera=cameras[i], same_shot=f.shot == scene.frame.shot,
                                person=lambda mask=mask, shape=shape, boxes=boxes, grown=grown, absent=absent:
                                _source_people(scene.store, mask, shape, boxes, fill.source_boxes_missed, grown,
                                               absent),
                                image=lambda key=key: _source_image(scene.store, key)))
    return views


def missed_frames(cameras: CamerasFile, humans: HumansFile | None) -> set[str]:
    """Frames with no fitted people in a shot where another frame has some: people do not leave a shot for one
    frame, the detector missed them there (and the person mask, made from the detections, is empty)."""
    if humans is None:
        return set()
    count = {f.image_name: len(f.people) for f in humans.frames}
    peopled = {f.shot for f in cameras.frames if count.get(f.image_name, 0) > 0}
    return {f.image_name for f in cameras.frames if f.image_name in count and count[f.image_name] == 0
            and f.shot is not None and f.shot in peopled}


def absent_track_boxes(cameras: CamerasFile, humans: HumansFile | None, image_name: str
                       ) -> list[tuple[float, float, float, float]]:
    """The boxes of the tracks fitted in frames of the frame's shot both before and after it but not in the frame
    itself (at the shot's first or last frame: in the frame next to it), from the nearest such frame on each side:
    people do not leave a shot for a frame, the detector missed them there, so the frame's person mask (made from
    its detections) does not hold them."""
    by_name = cameras.by_name()
    shot = by_name[image_name].shot if image_name in by_name else None
    if humans is None or shot is None:
        return []
    frames = [f for f in humans.frames if f.image_name in by_name and by_name[f.image_name].shot == shot]
    at = next((k for k, f in enumerate(frames) if f.image_name == image_name), None)
    if at is None:
        return []
    here = {p.track_id for p in frames[at].people}
    nearest: list[dict[int, tuple[float, float, float, float]]] = []
    for side in (frames[at - 1::-1] if at else [], frames[at + 1:]):
        found: dict[int, tuple[float, float, float, float]] = {}
        for f in side:
            for p in f.people:
                if p.track_id not in here:
                    found.setdefault(p.track_id, (p.box.x0, p.box.y0, p.box.x1, p.box.y1))
        nearest.append(found)
    before, after = nearest
    # a track fitted on one side only may have ended or begun there (or be one person split in two tracks); at the
    # shot's first or last frame, one seen in the frame next to it counts
    nextdoor = {p.track_id for k in (at - 1, at + 1) if 0 <= k < len(frames) for p in frames[k].people}
    tracks = set(before) & set(after) if 0 < at < len(frames) - 1 else set(before) | set(after)
    return [box for t in sorted(tracks) if (t in before and t in after) or t in nextdoor
            for box in (before.get(t), after.get(t)) if box is not None]


def source_boxes(humans: HumansFile | None, image_name: str) -> list[tuple[float, float, float, float]]:
    """The detection boxes of a frame's fitted people (humans.json; none where it has no such frame)."""
    found = None if humans is None else humans.frame(image_name)
    return [] if found is None else [(p.box.x0, p.box.y0, p.box.x1, p.box.y1) for p in found.people]


def _source_people(store: ObjectStore, mask_name: str, shape: tuple[int, int],
                   boxes: list[tuple[float, float, float, float]], missed_below: float, grown_px: int = 0,
                   absent: Sequence[tuple[float, float, float, float]] = ()) -> np.ndarray | None:
    """A source frame's people: its person mask (shrunk by `grown_px`, the dilation the ingest grew it by), the
    boxes of its fitted people the mask missed (less than `missed_below` of the box masked: the segmentation found
    nobody the fitting found) and the `absent` boxes (people its detector missed); None where the mask does not
    read."""
    mask = _read_mask(store, mask_name, shape)
    if mask is None:
        return None
    mask = shrink_mask(mask, grown_px)
    inside = [boxes_mask(shape, [b], margin=0.0) for b in boxes]
    missed = [b for b, box in zip(boxes, inside) if box[mask].sum() < missed_below * max(box.sum(), 1)]
    return mask | boxes_mask(shape, missed + list(absent))


def set_points(store: ObjectStore) -> np.ndarray | None:
    """The SfM points (world) where the sfm stage made them and they read; None otherwise (the hole's depth then
    comes from the NeRF's surface around it alone; a file that does not read is logged)."""
    try:
        data = store.get_bytes(keys.SPARSE_POINTS)
    except ObjectNotFound:
        return None
    try:
        return ply_vertices(data)[0]
    except (ValueError, KeyError, StopIteration) as exc:
        log.warning("the SfM points %s do not read (%s): the removal's depth comes from the NeRF alone",
                    keys.SPARSE_POINTS, exc)
        return None


def _source_image(store: ObjectStore, key: str) -> np.ndarray:
    bgr = _read_image(store, key, cv2.IMREAD_COLOR)
    if bgr is None:
        raise MissingArtifact(f"the frame image {key} is not in the store")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def appearance_index(image_names: list[str], cameras: CamerasFile, image_name: str) -> int | None:
    """The NeRF's appearance embedding for a frame: its own where it was trained on, else the first trained frame
    of its shot (same light), else None (the mean look)."""
    if image_name in image_names:
        return image_names.index(image_name)
    by_name = cameras.by_name()
    shot = by_name[image_name].shot if image_name in by_name else None
    if shot is not None:
        for i, name in enumerate(image_names):
            if name in by_name and by_name[name].shot == shot:
                return i
    return None


def build_body_model(body_model: str) -> BodyModel:
    """The body model humans.json was fitted with (its `body_model`), built as the humans stage builds it (SMPL
    needs the user's model files)."""
    from services.humans.config import HumansStageConfig
    from services.humans.exports import body_model_option
    from services.humans.stage import build_body_model as stage_body_model

    return stage_body_model(HumansStageConfig(body_model=body_model_option(body_model)))


def track_index(people: list[PersonFit], track_id: int, image_name: str) -> int:
    for i, p in enumerate(people):
        if p.track_id == track_id:
            return i
    raise Sitcoms3dError(f"track {track_id} is not fitted in frame {image_name!r} (tracks there: "
                         f"{sorted(p.track_id for p in people)})", ErrorCode.NOT_FOUND)


def apply_edit(request: EditRequest, scene: FrameScene, body: Callable[[], BodyModel], render: SetRenderer
               ) -> np.ndarray:
    """The edited frame (uint8 RGB). `body()` gives the body model; it is asked for only where the frame has people."""
    meshes = body_meshes(body(), scene.people, scene.world_scale) if scene.people else []
    if isinstance(request, RemovePerson):
        target = track_index(scene.people, request.track_id, scene.frame.image_name)
        sources = source_views(scene, meshes[target][0].mean(0), request.fill)
        return remove_person(scene.image, scene.camera, meshes, target, render, scene.person_mask,
                             request.dilate_px, request.feather_px, request.render_downscale, sources,
                             request.fill, person_outlines(scene.people), scene.mask_dilation_px,
                             set_points(scene.store) if request.fill.depth_planes else None).image
    assert isinstance(request, InsertObject)
    mesh: Mesh = posed_object(object_mesh(request.object), request.pose, scene.world_scale)
    return insert_object(scene.image, scene.camera, mesh, request.colour, meshes, render=render,
                         render_downscale=request.render_downscale,
                         person_mask=segmented_people(scene) if request.people_occlusion == "mask" else None,
                         set_margin=request.set_depth_margin).image


def person_outlines(people: list[PersonFit]) -> list[PersonOutline]:
    """Each fitted person's detection box and keypoints (humans.json), in the fits' order."""
    return [PersonOutline(box=(p.box.x0, p.box.y0, p.box.x1, p.box.y1), keypoints=np.asarray(p.keypoints, float))
            for p in people]


def segmented_people(scene: FrameScene) -> np.ndarray | None:
    """The frame's people as the segmentation found them: its stored person mask shrunk by the dilation the
    ingest grew it by; None without a mask."""
    if scene.person_mask is None:
        return None
    return shrink_mask(scene.person_mask, scene.mask_dilation_px)


def nerf_set_renderer(model, appearance) -> SetRenderer:
    """The NeRF's static set under one appearance embedding, as a SetRenderer (whole images: for the command line
    and benchmarks; the API renders in bands under its time limit)."""
    from services.nerf.export import render_camera

    return lambda K, c2w, width, height: render_camera(model, K, c2w, width, height, appearance)
