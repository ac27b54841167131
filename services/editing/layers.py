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
RENDER_BAND_PX = 16  # render_where's bands: this many rows, each cut into runs of the needed columns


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


def render_where(render: SetRenderer, camera: PinholeCamera, window: Window, wanted: np.ndarray,
                 downscale: float = 1.0, band_px: int = RENDER_BAND_PX) -> tuple[CameraRender, np.ndarray]:
    """The set inside `window` rendered only around its `wanted` pixels ([h, w] bool, window coordinates): in bands
    of `band_px` rows, each cut into the runs of columns with wanted pixels (gaps under `band_px` bridged), each run
    rendered as `render_window` does; a person's outline leaves much of its bounding window out. Also [h, w] bool:
    the pixels rendered (rgb and depth 0 elsewhere)."""
    x0, y0, x1, y1 = window
    h, w = y1 - y0, x1 - x0
    rgb, depth = np.zeros((h, w, 3), np.uint8), np.zeros((h, w), np.float32)
    done = np.zeros((h, w), bool)
    for r0 in range(0, h, band_px):
        r1 = min(r0 + band_px, h)
        cols = np.flatnonzero(wanted[r0:r1].any(0))
        if not len(cols):
            continue
        cuts = np.flatnonzero(np.diff(cols) > band_px)
        for c0, c1 in zip(cols[np.r_[0, cuts + 1]], cols[np.r_[cuts, len(cols) - 1]] + 1):
            part = render_window(render, camera, (x0 + c0, y0 + r0, x0 + c1, y0 + r1), downscale)
            rgb[r0:r1, c0:c1], depth[r0:r1, c0:c1], done[r0:r1, c0:c1] = part.rgb, part.depth, True
    return CameraRender(rgb=rgb, depth=depth), done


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
