"""The opt-in YOLOv8 person detector (services/persons/yolo_detector.py): letterboxing and decoding without the
model; the real graph on real photos where it is installed (SITCOMS3D_WITH_YOLO=1) and the data is present."""

from __future__ import annotations

import numpy as np
import pytest

from services.persons.yolo_detector import (
    YoloDetectorConfig,
    YoloPersonDetector,
    decode,
    find_yolo_graph,
    letterbox,
)
from shared.errors import Sitcoms3dError
from tests.conftest import shared_data
from tests.persons.test_persons import PANOPTIC, read_rgb


def test_letterbox_centres_the_image_on_grey_and_says_where():
    image = np.zeros((100, 200, 3), np.uint8)
    tensor, scale, (dx, dy) = letterbox(image, 64)
    assert tensor.shape == (1, 3, 64, 64) and tensor.dtype == np.float32
    assert (scale, dx, dy) == (0.32, 0.0, 16.0)
    assert np.allclose(tensor[0, :, 0, 0], 114 / 255) and np.allclose(tensor[0, :, 32, 32], 0.0)


def test_decode_maps_back_to_image_pixels_takes_either_class_and_suppresses_duplicates():
    # Three anchors in a 64-px letterbox of a 200x100 image (scale 0.32, offset y 16): a person (class 0), the
    # same person again a little shifted and weaker (suppressed), the person's upper body (IoU 0.27, but inside the
    # person's box: dropped), a lying person (class 1); one weak anchor.
    rows = np.array([
        [32.0, 32.0, 16.0, 32.0, 0.9, 0.1],
        [33.0, 32.0, 16.0, 32.0, 0.6, 0.0],
        [32.0, 24.0, 10.0, 14.0, 0.5, 0.0],
        [10.0, 40.0, 12.0, 4.0, 0.05, 0.7],
        [50.0, 20.0, 8.0, 8.0, 0.1, 0.1],
    ])
    boxes = decode(rows.T, 0.32, (0.0, 16.0), (200, 100), YoloDetectorConfig(score_threshold=0.25))
    assert [round(b.score, 2) for b in boxes] == [0.9, 0.7]
    first = boxes[0]
    assert np.allclose([first.x0, first.y0, first.x1, first.y1], [75.0, 0.0, 125.0, 100.0])
    assert np.allclose([boxes[1].x0, boxes[1].x1], [12.5, 50.0])
    assert decode(np.zeros((6, 0)), 1.0, (0.0, 0.0), (10, 10), YoloDetectorConfig()) == []


def test_decode_keeps_a_second_person_inside_a_box_that_spans_two_and_boxes_inside_a_group_box():
    """In a 200x100 image (no letterbox): a person A, a second person standing behind A to one side (a box inside A's,
    off A's axis: a person, kept), A's upper body (inside A's box and centred on it: a part, dropped), a person C, a
    box around the whole frame (it holds A and C: a group's box) and a small box inside it only (kept)."""
    rows = np.array([
        [60.0, 50.0, 60.0, 90.0, 0.9, 0.0],  # A: 30..90 x 5..95
        [150.0, 52.5, 40.0, 85.0, 0.8, 0.0],  # C
        [60.0, 30.0, 50.0, 40.0, 0.6, 0.0],  # A's upper body
        [100.0, 50.0, 200.0, 100.0, 0.5, 0.0],  # the whole frame
        [75.0, 50.0, 24.0, 76.0, 0.4, 0.0],  # behind A, 0.25 of A's width off its axis
        [100.0, 50.0, 20.0, 40.0, 0.3, 0.0],  # inside the whole-frame box only
    ])
    boxes = decode(rows.T, 1.0, (0.0, 0.0), (200, 100), YoloDetectorConfig(score_threshold=0.25))
    assert [round(b.score, 2) for b in boxes] == [0.9, 0.8, 0.5, 0.4, 0.3]


def _installed() -> bool:
    try:
        import onnxruntime  # noqa: F401

        find_yolo_graph()
    except (ImportError, Sitcoms3dError):
        return False
    return True


@pytest.mark.skipif(not _installed(), reason="the YOLOv8 detector is opt-in: SITCOMS3D_WITH_YOLO=1 bash scripts/setup.sh")
def test_the_real_graph_finds_people_seen_from_behind_and_nobody_in_a_blank_frame():
    """00_13 at 00006859: three people, one walking away from the camera (no face), whom SSDLite scores 0.23."""
    detector = YoloPersonDetector(YoloDetectorConfig(num_threads=1))
    boxes = detector.detect(read_rgb(shared_data(*PANOPTIC, "00_13", "00_13_00006859.jpg")))
    assert len(boxes) >= 3
    back = [b for b in boxes if b.x0 < 1250 < b.x1 and b.y0 < 700 < b.y1]  # the woman walking away, right
    assert back and back[0].score >= YoloDetectorConfig().score_threshold
    assert detector.detect(np.full((360, 640, 3), 127, np.uint8)) == []
