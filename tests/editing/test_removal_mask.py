"""The removal's hole and its fill order with known answers on a hand-made scene: two box "people" seen by one
camera, one in front of the other; the fitted bodies are placed beside where the people are (as monocular fits
are), the segmentation and the detections are where they really are."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from services.editing.layers import people_depths
from services.editing.removal import (
    PersonOutline,
    inpaint_from_set,
    removal_mask,
    remove_person,
)
from services.nerf.export import CameraRender
from services.persons.masker import dilate_mask
from shared.contracts.editing import RemovalFill
from shared.synthetic.render import PinholeCamera

W, H = 240, 160
CAMERA = PinholeCamera(np.array([[300.0, 0, W / 2], [0, 300.0, H / 2], [0, 0, 1]]), np.eye(4), W, H)
GROWN_PX = 3  # the ingest's dilation of the stored mask
SET, NERF, RED = (128, 128, 128), (40, 160, 90), (255, 0, 0)
# nose, eyes, ears, shoulders, hips, knees, ankles (left, right) about a box person's centre, metres (camera
# axes: y down)
JOINTS_AT = (0, 1, 2, 3, 4, 5, 6, 11, 12, 13, 14, 15, 16)
JOINTS = np.array([[0, -0.7, 0], [0.04, -0.72, 0], [-0.04, -0.72, 0], [0.09, -0.7, 0], [-0.09, -0.7, 0],
                   [0.18, -0.5, 0], [-0.18, -0.5, 0], [0.12, 0.05, 0], [-0.12, 0.05, 0], [0.12, 0.4, 0],
                   [-0.12, 0.4, 0], [0.12, 0.75, 0], [-0.12, 0.75, 0]])


def _person(x: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    box = trimesh.creation.box(extents=(0.4, 1.6, 0.3))
    return np.asarray(box.vertices) + [x, 0.0, z], np.asarray(box.faces, np.int64)


@pytest.fixture(scope="module")
def scene():
    pytest.importorskip("embreex")
    truth = [_person(0.0, 5.0), _person(0.35, 4.0)]  # 0: the one removed; 1: in front of it, overlapping
    depths = people_depths(CAMERA, truth)
    front = depths[..., 1] < depths[..., 0]
    seen = [np.isfinite(depths[..., 0]) & ~front, np.isfinite(depths[..., 1]) & front]
    fitted = [(truth[0][0] + [-0.35, 0.0, 0.0], truth[0][1]), (truth[1][0] + [0.1, 0.0, 0.0], truth[1][1])]
    outlines = []
    for (verts, _), px in zip(truth, seen):
        rows, cols = np.nonzero(px)
        keypoints = np.zeros((23, 3))
        uv, _ = CAMERA.project(verts.mean(0) + JOINTS)
        keypoints[list(JOINTS_AT)] = np.column_stack([uv, np.ones(len(uv))])  # the detected skeleton: on the person
        outlines.append(PersonOutline(box=(cols.min(), rows.min(), cols.max() + 1.0, rows.max() + 1.0),
                                      keypoints=keypoints))
    stored = dilate_mask(seen[0] | seen[1], GROWN_PX) > 0  # the frame's mask as the ingest stores it
    return seen, fitted, outlines, stored


def test_the_hole_takes_the_persons_segmented_pixels_and_keeps_the_person_in_front(scene):
    seen, fitted, outlines, stored = scene
    assert seen[0].sum() > 300 and seen[1].sum() > 300
    new = removal_mask(CAMERA, fitted, 0, stored, 2, outlines, GROWN_PX)
    # the pixels the removed person shows in, though its body lies beside it; the person in front stays, though
    # its body is off too (where the two meet, a binary mask cannot tell whose a pixel is to a pixel or two)
    assert new.hole[seen[0]].mean() > 0.97
    assert new.hole[seen[1]].mean() < 0.03
    before = removal_mask(CAMERA, fitted, 0, stored, 2)  # the body and the segmentation near it
    assert before.hole[seen[0]].mean() < 0.9


def _red_excess(rgb: np.ndarray) -> np.ndarray:
    """Red over green per pixel: 255 for the red person, 0 for the grey set, negative for the stand-in NeRF."""
    return rgb.astype(int) @ [1, -1, 0]


def _flat_nerf(depth_from_col: int):
    """A stand-in NeRF: one colour, a set surface at z = 8 only right of full-image column `depth_from_col`."""

    def render(K, c2w, width, height) -> CameraRender:
        x0 = CAMERA.K[0, 2] - K[0, 2]  # the window's offset in the frame (render_window shifts the principal point)
        cols = np.arange(width)[None, :] + x0 + 0.5
        depth = np.where(cols >= depth_from_col, 8.0, 0.0) * np.ones((height, 1))
        return CameraRender(rgb=np.full((height, width, 3), NERF, np.uint8), depth=depth.astype(np.float32))

    return render


def test_the_nerf_fills_before_inpainting_which_never_takes_a_person(scene):
    seen, fitted, outlines, stored = scene
    image = np.full((H, W, 3), SET, np.uint8)
    image[seen[0]] = (200, 200, 60)
    image[seen[1]] = RED
    split = W // 2 - 8  # the NeRF has no surface left of this column
    res = remove_person(image, CAMERA, fitted, 0, _flat_nerf(split), stored, dilate_px=2, feather_px=0,
                        fill=RemovalFill(source_frames=0, colour_match=False), outlines=outlines,
                        mask_grown_px=GROWN_PX)
    hole = res.mask.hole
    cols = np.arange(W)[None, :].repeat(H, 0)
    nerf, last = hole & (cols >= split), hole & (cols < split)
    assert nerf.sum() > 100 and last.sum() > 100
    assert (res.image[nerf] == NERF).all()  # where the NeRF sees the set, its render
    # where it sees nothing, inpainted from the set around (the frame's, the NeRF's fill): the red person beside
    # the hole gives nothing (red over green: 255 from the person, 0 from the frame's set, < 0 from the NeRF's)
    assert _red_excess(res.image[last]).max() <= 2
    inpainted = remove_person(image, CAMERA, fitted, 0, _flat_nerf(split), stored, dilate_px=2, feather_px=0,
                              fill=RemovalFill(source_frames=0, colour_match=False, unseen="inpaint"),
                              outlines=outlines, mask_grown_px=GROWN_PX)
    assert _red_excess(inpainted.image[hole]).max() <= 2  # asked to inpaint: the set, never the red person


def test_inpainting_leaves_the_people_around_the_hole_out():
    image = np.full((40, 60, 3), SET, np.uint8)
    hole = np.zeros((40, 60), bool)
    hole[10:30, 20:40] = True
    people = np.zeros_like(hole)
    people[10:30, 40:50] = True  # a person right beside the hole
    image[people] = RED
    out = inpaint_from_set(image, hole, people)
    assert _red_excess(out[hole]).max() <= 2
