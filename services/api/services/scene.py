"""The trained NeRF of an episode: its scene summary, and renders of new cameras from its checkpoint."""

from __future__ import annotations

import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import torch

from services.api.deps import AppServices
from services.api.services.episodes import episode_store, stage_state
from services.editing.episode import build_body_model, frame_people, read_humans
from services.editing.meshes import body_meshes
from services.editing.people_render import with_people
from services.humans.body.interface import BodyModel
from services.nerf.scene_box import ray_aabb
from services.nerf.export import CameraRender, appearance_of, depth_png16, render_camera
from services.nerf.trainer import LoadedModel, load_checkpoint
from shared.contracts import artifacts as keys
from shared.contracts.jobs import EpisodeRecord, Stage
from shared.contracts.scene import (DensityGridInfo, NerfArtifacts, NerfTraining, RenderRequest, SceneBox,
                                    SceneBoxOut, SceneInfo, SelectedViews, TrainingSummary)
from shared.errors import InputError, MissingArtifact, TransientError
from shared.geometry.density_grid import read_grid_header
from shared.store.base import ObjectNotFound, PrefixedStore
from shared.synthetic.render import PinholeCamera

SCENE_KEYS = (keys.NERF_SCENE_BOX, keys.NERF_TRAINING, keys.NERF_VIEWS, keys.NERF_CHECKPOINT)


def _missing(svc: AppServices, episode: EpisodeRecord, absent: list[str]) -> MissingArtifact:
    return MissingArtifact(f"the trained NeRF is not available yet (nerf job: "
                           f"{stage_state(svc, episode, Stage.NERF)}; missing {', '.join(absent)})")


def _require(svc: AppServices, episode: EpisodeRecord, store: PrefixedStore, needed: tuple[str, ...]) -> None:
    absent = [k for k in needed if not store.exists(k)]
    if absent:
        raise _missing(svc, episode, absent)


def _optional(store: PrefixedStore, key: str) -> str | None:
    return key if store.exists(key) else None


def _grid_info(store: PrefixedStore) -> DensityGridInfo | None:
    try:
        with store.open(keys.NERF_DENSITY_GRID) as fh:  # reads the zip directory and the arrays' headers only
            shape, w2g = read_grid_header(fh)
    except ObjectNotFound:
        return None
    voxel = np.linalg.norm(np.linalg.inv(w2g)[:3, :3], axis=0)
    return DensityGridInfo(key=keys.NERF_DENSITY_GRID, shape=shape, world_to_grid=w2g.tolist(),  # type: ignore[arg-type]
                           voxel_size=tuple(float(v) for v in voxel))  # type: ignore[arg-type]


def scene_info(svc: AppServices, episode_id: str, tenant: str) -> SceneInfo:
    episode, store = episode_store(svc, episode_id, tenant)
    _require(svc, episode, store, SCENE_KEYS)
    box = store.get_model(keys.NERF_SCENE_BOX, SceneBox)
    training = store.get_model(keys.NERF_TRAINING, NerfTraining)
    views = store.get_model(keys.NERF_VIEWS, SelectedViews)
    artifacts = NerfArtifacts(
        checkpoint=keys.NERF_CHECKPOINT, density_grid=_optional(store, keys.NERF_DENSITY_GRID),
        mesh=_optional(store, keys.NERF_MESH), mesh_glb=_optional(store, keys.NERF_MESH_GLB),
        video=_optional(store, keys.NERF_VIDEO),
        renders=[i.key for i in store.list(keys.NERF_RENDERS_PREFIX)])
    return SceneInfo(
        episode_id=episode.id,
        scene_box=SceneBoxOut(aabb_min=box.aabb_min, aabb_max=box.aabb_max, center=tuple(box.center.tolist()),
                              scale=box.scale, world_to_model=box.world_to_model_matrix().tolist(),
                              model_to_world=box.model_to_world_matrix().tolist()),
        training=TrainingSummary(steps=training.steps, train_seconds=training.train_seconds,
                                 final_psnr=training.final_psnr, stopped_by=training.stopped_by),
        views=views.views,
        # The stage trains on the selected views in this order: embedding i belongs to views[i].
        appearance_frames=views.views,
        density_grid=_grid_info(store),
        artifacts=artifacts,
    )


def loaded_model(svc: AppServices, episode: EpisodeRecord, store: PrefixedStore) -> LoadedModel:
    try:
        version = store.version(keys.NERF_CHECKPOINT)  # one HEAD: existence and the cache key
    except ObjectNotFound:
        raise _missing(svc, episode, [keys.NERF_CHECKPOINT]) from None

    def load() -> LoadedModel:
        with tempfile.TemporaryDirectory(prefix="sitcoms3d-render-", dir=svc.settings.work_dir) as tmp:
            path = store.get_file(keys.NERF_CHECKPOINT, Path(tmp) / "checkpoint.pt")
            return load_checkpoint(path, svc.settings.render_device)

    return svc.models.get_or_load((store.prefix, version), load)


class RenderBudget:
    """When a render in progress must stop, checked between its bands: past its time limit (refused: too many
    pixels), or once its server shuts down (abandoned, so that a render never holds up the process's exit)."""

    def __init__(self, deadline: float, closing: threading.Event) -> None:
        self.deadline, self.closing = deadline, closing

    def check(self, rows_done: int, rows: int) -> None:
        if self.closing.is_set():
            raise TransientError("this server is shutting down: the render was abandoned, retry shortly")
        if time.monotonic() > self.deadline:
            raise InputError(f"the render would exceed this server's time budget after {rows_done} of {rows} rows: "
                             "ask for fewer pixels")


class RenderGate:
    """At most `slots` renders at once in this API process; a request finding none free is answered 503 at once
    (never queued behind a long render), as is every request once `close` was called (the app's shutdown)."""

    def __init__(self, slots: int) -> None:
        self._slots = threading.BoundedSemaphore(slots)
        self._closing = threading.Event()

    @contextmanager
    def slot(self, time_limit_s: float) -> Iterator[RenderBudget]:
        if self._closing.is_set() or not self._slots.acquire(blocking=False):
            raise TransientError("every render slot of this server is busy: retry shortly")
        try:
            yield RenderBudget(time.monotonic() + time_limit_s, self._closing)
        finally:
            self._slots.release()

    def close(self) -> None:
        """Stop the renders in progress at their next band, and start no other."""
        self._closing.set()


def render_bands(model, K: np.ndarray, c2w: np.ndarray, width: int, height: int, appearance,
                 band_pixels: int, budget: RenderBudget) -> CameraRender:
    """The image in horizontal bands (each a camera with shifted principal point), so memory stays bounded by a band
    and the budget is checked between bands: an image that cannot finish in time is refused, not ground out."""
    rows = max(1, band_pixels // width)
    parts = []
    for top in range(0, height, rows):
        budget.check(top, height)
        band = np.array(K, dtype=np.float64)
        band[1, 2] -= top
        parts.append(render_camera(model, band, c2w, width, min(rows, height - top), appearance))
    return CameraRender(rgb=np.concatenate([p.rgb for p in parts]), depth=np.concatenate([p.depth for p in parts]))


def body_model(svc: AppServices, name: str) -> BodyModel:
    """The body model an episode's people were fitted with, built once per API process."""
    return svc.bodies.get_or_load(name, lambda: build_body_model(name))


def sees_box(K: np.ndarray, c2w: np.ndarray, width: int, height: int, box: SceneBox, samples: int = 9) -> bool:
    """Whether any of a grid of the camera's rays passes through the scene box in front of the camera (the
    renderer's own slab test, services.nerf.scene_box.ray_aabb)."""
    u, v = np.meshgrid(np.linspace(0, width, samples), np.linspace(0, height, samples))
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1)
    dirs = torch.as_tensor((pix @ np.linalg.inv(K).T) @ c2w[:3, :3].T)
    origins = torch.as_tensor(c2w[:3, 3]).expand_as(dirs)
    _, _, hit = ray_aabb(origins, dirs, torch.as_tensor(box.aabb_min, dtype=dirs.dtype),
                         torch.as_tensor(box.aabb_max, dtype=dirs.dtype))
    return bool(hit.any())


def render_png(svc: AppServices, episode_id: str, tenant: str, request: RenderRequest) -> bytes:
    """PNG of the static set seen by the requested camera: 8-bit RGB, or 16-bit z-depth (world units x 1000); with
    `people_frame`, that frame's fitted people drawn in by depth."""
    pixels = request.width * request.height
    if pixels > svc.settings.render_max_pixels:
        raise InputError(f"{request.width}x{request.height} is {pixels} pixels, more than the "
                         f"{svc.settings.render_max_pixels} this server renders")
    episode, store = episode_store(svc, episode_id, tenant)
    people, humans = [], None
    if request.people_frame is not None:
        humans = read_humans(store)
        people = frame_people(humans, request.people_frame)
    with svc.render_gate.slot(svc.settings.render_time_limit_s) as budget:
        loaded = loaded_model(svc, episode, store)
        if not sees_box(request.K(), request.c2w(), request.width, request.height, loaded.model.scene_box):
            raise InputError("the camera looks nowhere near the set: none of its rays passes through the NeRF's "
                             "scene box (GET /v1/episodes/{id}/scene gives the box)")
        index = None
        if request.appearance_frame is not None:
            if request.appearance_frame not in loaded.image_names:
                raise InputError(f"appearance_frame {request.appearance_frame!r} is not a frame this NeRF trained on "
                                 f"(GET /v1/episodes/{episode_id}/scene lists appearance_frames)")
            index = loaded.image_names.index(request.appearance_frame)
        view = render_bands(loaded.model, request.K(), request.c2w(), request.width, request.height,
                            appearance_of(loaded.model, index), svc.settings.render_band_pixels, budget)
        if people and humans is not None:
            camera = PinholeCamera(request.K(), request.c2w(), request.width, request.height)
            meshes = body_meshes(body_model(svc, humans.body_model), people, humans.world_scale)
            view = with_people(view, camera, meshes, [p.track_id for p in people])
    image = depth_png16(view.depth) if request.output == "depth" else cv2.cvtColor(view.rgb, cv2.COLOR_RGB2BGR)
    ok, png = cv2.imencode(".png", image)
    assert ok, "PNG encoding failed"
    return png.tobytes()
