"""The masks handed to COLMAP: it drops every keypoint of a frame whose mask file is missing, so a frame the masker
left without a mask (masker "none", or a masker that failed on it) must still get an all-keep mask."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.sfm.stage import write_colmap_masks
from shared.contracts.frames import FrameIndex, FrameRecord


def test_frames_without_a_person_mask_get_an_all_keep_mask_and_no_masks_give_none(tmp_path: Path):
    masks = tmp_path / "masks"
    masks.mkdir()
    person = np.zeros((4, 6), np.uint8)
    person[1:3, 2:4] = 255
    cv2.imwrite(str(masks / "a.png"), person)
    index = FrameIndex(frames=[
        FrameRecord(image_name="images/a.jpg", source="a.jpg", width=6, height=4, mask_name="a.png"),
        FrameRecord(image_name="images/b.jpg", source="b.jpg", width=6, height=4, mask_name=None)])
    out = write_colmap_masks(index, masks, tmp_path / "colmap")
    a = cv2.imread(str(out / "images/a.jpg.png"), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(out / "images/b.jpg.png"), cv2.IMREAD_GRAYSCALE)
    assert (a == 255 - person).all()  # 0 (drop) on the person only
    assert b.shape == (4, 6) and (b == 255).all()
    unmasked = FrameIndex(frames=[index.frames[1]])
    assert write_colmap_masks(unmasked, masks, tmp_path / "none") is None
