"""Person removal: the track's pixels in one frame (its fitted body projected, with the segmentation's person
pixels around it, dilated) filled with the set seen by that frame's camera, faded into the frame at the border.
People nearer the camera than the removed person (depth order from the fitted meshes) are kept. Pixels of a
person standing behind the removed one are filled with the set: nothing there says how that person looks."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from services.editing.layers import SetRenderer, mask_window, people_depths, render_window
from services.editing.meshes import Mesh
from services.persons.masker import dilate_mask
from shared.synthetic.render import PinholeCamera

SEGMENTATION_REACH_PX = 12  # segmentation pixels this close to the projected body belong to it


@dataclass(frozen=True)
class RemovalMask:
    hole: np.ndarray  # bool [H, W]: pixels replaced by the set
    kept: np.ndarray  # bool [H, W]: pixels of other people in front of the removed one, never replaced


@dataclass(frozen=True)
class RemovalResult:
    image: np.ndarray  # uint8 [H, W, 3]
    mask: RemovalMask
    fill: np.ndarray  # float [H, W] in [0, 1]: weight of the set render in each pixel


def removal_mask(camera: PinholeCamera, meshes: list[Mesh], target: int, person_mask: np.ndarray | None,
                 dilate_px: int) -> RemovalMask:
    """The hole for `meshes[target]`; `person_mask` (bool, every person of the frame) adds the segmented pixels
    near its body."""
    depths = people_depths(camera, meshes)
    own_depth = depths[..., target]
    body = np.isfinite(own_depth)
    others = np.delete(depths, target, axis=-1).min(axis=-1, initial=np.inf)
    kept = others < own_depth  # another person is nearer (or the removed one is not there at all)
    hole = body.copy()
    if person_mask is not None:
        hole |= person_mask & (dilate_mask(body, SEGMENTATION_REACH_PX + dilate_px) > 0)
    hole = (dilate_mask(hole, dilate_px) > 0) & ~kept
    return RemovalMask(hole=hole, kept=kept)


def feather_weights(hole: np.ndarray, kept: np.ndarray, feather_px: int) -> np.ndarray:
    """1 in the hole, falling linearly to 0 over `feather_px` outside it; 0 on kept pixels."""
    if feather_px <= 0:
        weight = hole.astype(float)
    else:
        outside = cv2.distanceTransform((~hole).astype(np.uint8), cv2.DIST_L2, 3)
        weight = np.clip(1.0 - outside / (feather_px + 1.0), 0.0, 1.0)
    return np.where(kept, 0.0, weight)


def remove_person(frame_rgb: np.ndarray, camera: PinholeCamera, meshes: list[Mesh], target: int,
                  render: SetRenderer, person_mask: np.ndarray | None = None, dilate_px: int = 6,
                  feather_px: int = 4, render_downscale: float = 1.0) -> RemovalResult:
    """The frame with person `target` replaced by the set; the set is rendered only around the hole (at
    1/`render_downscale` of the frame's resolution)."""
    mask = removal_mask(camera, meshes, target, person_mask, dilate_px)
    weight = feather_weights(mask.hole, mask.kept, feather_px)
    out = frame_rgb.copy()
    window = mask_window(weight > 0)
    if window is not None:
        x0, y0, x1, y1 = window
        view = render_window(render, camera, window, render_downscale)
        w = weight[y0:y1, x0:x1, None]
        out[y0:y1, x0:x1] = np.clip(np.rint(frame_rgb[y0:y1, x0:x1] * (1 - w) + view.rgb * w), 0, 255).astype(np.uint8)
    return RemovalResult(image=out, mask=mask, fill=weight)


def telea_baseline(frame_rgb: np.ndarray, hole: np.ndarray, radius: int = 5) -> np.ndarray:
    """OpenCV's Telea inpainting of the same hole: the 2D baseline the 3D fill is measured against."""
    return cv2.inpaint(np.ascontiguousarray(frame_rgb), hole.astype(np.uint8) * 255, radius, cv2.INPAINT_TELEA)
