"""The fitted people of one frame drawn into any camera: shaded body meshes composited with the set by depth, for
single renders and for an orbit video of that moment."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from services.editing.layers import composite, shaded_layer, surface_depth
from services.editing.meshes import Mesh
from services.nerf.export import CameraRender, orbit_target, orbit_video
from shared.contracts.cameras import CamerasFile
from shared.synthetic.render import PinholeCamera

TRACK_COLOURS = ((66, 135, 245), (235, 87, 87), (80, 200, 120), (245, 190, 65), (170, 110, 230), (60, 200, 210),
                 (240, 140, 200), (150, 150, 150))


def track_colour(track_id: int) -> tuple[int, int, int]:
    return TRACK_COLOURS[track_id % len(TRACK_COLOURS)]


def with_people(view: CameraRender, camera: PinholeCamera, meshes: list[Mesh], track_ids: list[int]) -> CameraRender:
    """The set render with the bodies over it where they are nearer than the set; depth the nearer of the two."""
    if not meshes:
        return view
    layer = shaded_layer(camera, meshes, [track_colour(t) for t in track_ids], surface_depth(view.depth))
    body_depth = layer.depth.min(axis=-1)
    on_body = (layer.coverage >= 0.5) & np.isfinite(body_depth)
    depth = np.where(on_body, body_depth, view.depth).astype(np.float32)
    return CameraRender(rgb=composite(view.rgb, layer), depth=depth)


def people_orbit_video(render: Callable[[np.ndarray, np.ndarray, int, int], CameraRender], cameras: CamerasFile,
                       centre: np.ndarray, meshes: list[Mesh], track_ids: list[int], out_path: Path,
                       frames: int = 24, width: int = 160, fps: float = 24.0) -> Path:
    """The NeRF's orbit video (services/nerf/export.py `orbit_video`) with one moment's people drawn into every
    frame, turned around the people (or, with nobody, around what the cameras look at; `centre`: the scene box
    centre)."""
    target = np.concatenate([v for v, _ in meshes]).mean(0) if meshes else orbit_target(cameras, centre)

    def frame(K: np.ndarray, c2w: np.ndarray, w: int, h: int) -> np.ndarray:
        return with_people(render(K, c2w, w, h), PinholeCamera(K, c2w, w, h), meshes, track_ids).rgb

    return orbit_video(frame, cameras, target, out_path, frames, width, fps)
