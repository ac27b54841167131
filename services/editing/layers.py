"""Pieces every edit shares: the set seen through a camera (a swappable renderer: the NeRF, or in tests and
benchmarks the generator's true set), crops of it, the fitted people's depth, and shaded meshes composited by
depth (ray cast with Embree through shared/synthetic/sitcom/mesh_render.py)."""

from __future__ import annotations

from collections.abc import Callable

import cv2
import numpy as np

from services.editing.meshes import Mesh, flat_colours
from services.nerf.export import CameraRender
from services.persons.masker import dilate_mask
from shared.synthetic.render import PinholeCamera
from shared.synthetic.sitcom.mesh_render import MeshLayer, cast_people, compose

# (K, camtoworld, width, height) -> the static set: RGB uint8 and z-depth (0 = no surface)
SetRenderer = Callable[[np.ndarray, np.ndarray, int, int], CameraRender]

Window = tuple[int, int, int, int]  # x0, y0, x1, y1 (pixels, x1 and y1 exclusive)

PERSON_GREY = (170, 170, 170)


def mask_window(mask: np.ndarray, grow: int = 0) -> Window | None:
    """The bounding window of a mask's pixels grown by `grow`, clipped to the image; None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    h, w = mask.shape
    return (max(int(xs.min()) - grow, 0), max(int(ys.min()) - grow, 0),
            min(int(xs.max()) + 1 + grow, w), min(int(ys.max()) + 1 + grow, h))


def shrink_mask(mask: np.ndarray, pixels: int) -> np.ndarray:
    """The mask's pixels farther than `pixels` from its outside (undoes a dilation, up to its closing of gaps)."""
    if pixels <= 0:
        return mask.astype(bool)
    return dilate_mask(~mask.astype(bool), pixels) == 0


def render_window(render: SetRenderer, camera: PinholeCamera, window: Window, downscale: float = 1.0) -> CameraRender:
    """The set inside `window` of the camera's image only (a camera with its principal point shifted), rendered at
    1/`downscale` of the resolution and resized back (colour bilinear, depth nearest)."""
    x0, y0, x1, y1 = window
    w, h = x1 - x0, y1 - y0
    K = np.array(camera.K, dtype=float)
    K[0, 2] -= x0
    K[1, 2] -= y0
    if downscale <= 1.0:
        return render(K, camera.camtoworld, w, h)
    sw, sh = max(1, int(np.ceil(w / downscale))), max(1, int(np.ceil(h / downscale)))
    small = render(np.diag([sw / w, sh / h, 1.0]) @ K, camera.camtoworld, sw, sh)
    return CameraRender(rgb=cv2.resize(small.rgb, (w, h), interpolation=cv2.INTER_LINEAR),
                        depth=cv2.resize(small.depth, (w, h), interpolation=cv2.INTER_NEAREST))


def surface_depth(depth: np.ndarray) -> np.ndarray:
    """Depth with "no surface" (0) as infinitely far."""
    return np.where(depth > 0, depth, np.inf)


def people_depths(camera: PinholeCamera, meshes: list[Mesh]) -> np.ndarray:
    """[H, W, P] each fitted person's nearest camera depth per pixel (inf where the body is not hit)."""
    if not meshes:
        return np.full((camera.height, camera.width, 0), np.inf)
    layer = cast_people(camera, [(v, f, flat_colours((v, f), PERSON_GREY)) for v, f in meshes],
                        np.full((camera.height, camera.width), np.inf), supersample=1)
    return layer.depth


def shaded_layer(camera: PinholeCamera, meshes: list[Mesh], colours: list[tuple[int, int, int]],
                 occluder_depth: np.ndarray, supersample: int = 2) -> MeshLayer:
    """The meshes Lambert-shaded (the generator's key light) where they are nearer than `occluder_depth`."""
    return cast_people(camera, [(v, f, flat_colours((v, f), c)) for (v, f), c in zip(meshes, colours)],
                       occluder_depth, supersample)


def composite(frame_rgb: np.ndarray, layer: MeshLayer) -> np.ndarray:
    """The frame with the layer's colour over it, blended by its per-pixel coverage (uint8)."""
    return np.clip(np.rint(compose(frame_rgb, layer)), 0, 255).astype(np.uint8)
