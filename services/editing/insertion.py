"""Object insertion: a mesh at a world pose, Lambert-shaded and ray cast in a frame's camera, hidden where the set
(the NeRF's depth) or a fitted person is nearer."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from services.editing.layers import SetRenderer, Window, composite, people_depths, render_window, shaded_layer, \
    surface_depth
from services.editing.meshes import Mesh
from shared.errors import InputError
from shared.synthetic.render import PinholeCamera

NEAR = 0.05


@dataclass(frozen=True)
class InsertionResult:
    image: np.ndarray  # uint8 [H, W, 3]
    visible: np.ndarray  # bool [H, W]: pixels the object shows in (at least half of each pixel's samples)


def object_window(camera: PinholeCamera, mesh: Mesh) -> Window:
    """The image window the object's projection can cover; InputError where it is behind or beside the camera."""
    uv, z = camera.project(mesh[0])
    front = z > NEAR
    if not front.any():
        raise InputError("the object is behind the camera of this frame: nothing of it can be seen")
    if not front.all():  # straddles the camera plane: its projection is unbounded
        return 0, 0, camera.width, camera.height
    lo, hi = np.floor(uv.min(0)).astype(int) - 1, np.ceil(uv.max(0)).astype(int) + 1
    x0, y0 = max(lo[0], 0), max(lo[1], 0)
    x1, y1 = min(hi[0], camera.width), min(hi[1], camera.height)
    if x0 >= x1 or y0 >= y1:
        raise InputError("the object projects outside this frame's image: move it into the camera's view")
    return int(x0), int(y0), int(x1), int(y1)


def masked_people_depth(camera: PinholeCamera, people: list[Mesh], person_mask: np.ndarray) -> np.ndarray:
    """[H, W] the people where the frame's person mask shows them: each mask pixel at the depth of the fitted body
    nearest it in the image (its own where a body covers it), inf elsewhere. The mask says where in the image the
    people are (a fitted body is placed a little off), the bodies only how far. A mask region no body touches
    (a person not fitted) hides nothing: how far it is is unknown."""
    depth = people_depths(camera, people).min(axis=-1, initial=np.inf)
    on_body = np.isfinite(depth)
    out = np.full(depth.shape, np.inf)
    if not on_body.any() or not person_mask.any():
        return out
    n, regions = cv2.connectedComponents(person_mask.astype(np.uint8), connectivity=8)
    touched = np.zeros(n, bool)
    touched[np.unique(regions[on_body & person_mask])] = True
    touched[0] = False
    shown = touched[regions]
    _, (iy, ix) = distance_transform_edt(~on_body, return_indices=True)
    out[shown] = depth[iy[shown], ix[shown]]
    return out


def occluder_depth(camera: PinholeCamera, window: Window, people: list[Mesh], render: SetRenderer | None = None,
                   set_depth: np.ndarray | None = None, render_downscale: float = 1.0,
                   person_mask: np.ndarray | None = None, set_margin: float = 0.0) -> np.ndarray:
    """[H, W] nearest of the set (a full-frame `set_depth`, else `render` inside `window`, its depth taken
    `set_margin` farther: a NeRF's fog pulls its expected depth nearer) and the people (where `person_mask` shows
    them, else their meshes' silhouettes); inf where neither is."""
    depth = np.full((camera.height, camera.width), np.inf)
    x0, y0, x1, y1 = window
    if set_depth is not None:
        depth[y0:y1, x0:x1] = surface_depth(set_depth[y0:y1, x0:x1])
    elif render is not None:
        depth[y0:y1, x0:x1] = surface_depth(render_window(render, camera, window, render_downscale).depth) * (
            1.0 + set_margin)
    people_depth = people_depths(camera, people).min(axis=-1, initial=np.inf) if person_mask is None else \
        masked_people_depth(camera, people, person_mask)
    return np.minimum(depth, people_depth)


def insert_object(frame_rgb: np.ndarray, camera: PinholeCamera, mesh: Mesh, colour: tuple[int, int, int],
                  people: list[Mesh], render: SetRenderer | None = None, set_depth: np.ndarray | None = None,
                  supersample: int = 2, render_downscale: float = 1.0, person_mask: np.ndarray | None = None,
                  set_margin: float = 0.0) -> InsertionResult:
    """The frame with the object composited; occluded by the set (`set_depth`, or `render`'s depth) and `people`
    (inside `person_mask` where one is given: the frame's people as segmented, undilated)."""
    window = object_window(camera, mesh)
    occluders = occluder_depth(camera, window, people, render, set_depth, render_downscale, person_mask, set_margin)
    layer = shaded_layer(camera, [mesh], [colour], occluders, supersample)
    return InsertionResult(image=composite(frame_rgb, layer), visible=layer.labels == 1)
