"""Person detection, segmentation and maskers, on real photos from ../shared/data where present."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from tests.conftest import shared_data

from services.persons import (
    BoxMasker,
    DetectorConfig,
    MaskerConfig,
    NoMasker,
    PersonBox,
    PersonDetector,
    PersonSegmenter,
    SegmentationMasker,
    build_masker,
    dilate_mask,
)
from services.persons.detector import find_frozen_graph, tile_windows
from services.persons.segmentation import crop_window, segments_to_mask
from services.persons.ssd_text_graph import SsdGraphSpec, cached_ssd_text_graph

cv2.setNumThreads(1)

PANOPTIC = ("panoptic_5view", "tests", "data", "panoptic_body3d", "demo")
COCO = ("h36m_coco_shelf", "tests", "data", "coco")
FOX = ("fox", "data", "nerf", "fox", "images")


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path))
    assert image is not None, path
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("ssd_cache")


@pytest.fixture(scope="module")
def detector(cache_dir) -> PersonDetector:
    return PersonDetector(DetectorConfig(cache_dir=cache_dir))


@pytest.fixture(scope="module")
def panoptic_image() -> np.ndarray:
    # Three people, all standing in view of camera 00_23 at this instant.
    return read_rgb(shared_data(*PANOPTIC, "00_23", "00_23_00006859.jpg"))


def test_text_graph_is_generated_once_and_cached_outside_the_package(cache_dir):
    graph = find_frozen_graph()
    first = cached_ssd_text_graph(graph, SsdGraphSpec(), cache_dir)
    mtime = first.stat().st_mtime_ns
    again = cached_ssd_text_graph(graph, SsdGraphSpec(), cache_dir)
    other = cached_ssd_text_graph(graph, SsdGraphSpec(nms_threshold=0.3), cache_dir)

    assert again == first and again.stat().st_mtime_ns == mtime
    assert other != first  # a different spec is a different file
    assert first.parent == cache_dir and graph.parent not in first.parents
    text = first.read_text()
    assert 'op: "DetectionOutput"' in text and text.count('op: "PriorBox"') == 6
    assert "Postprocessor/" not in text and "MultipleGridAnchorGenerator" not in text


def test_detector_finds_the_three_people_of_a_panoptic_view(detector, panoptic_image):
    boxes = detector.detect(panoptic_image)

    height, width = panoptic_image.shape[:2]
    assert len(boxes) == 3, boxes
    assert [b.score for b in boxes] == sorted((b.score for b in boxes), reverse=True)
    for box in boxes:
        assert 0 <= box.x0 < box.x1 <= width and 0 <= box.y0 < box.y1 <= height
        assert box.height > 1.5 * box.width  # standing people
        assert box.height > 0.5 * height
    # three different people side by side, not one person boxed three times
    centres = sorted((b.x0 + b.x1) / 2 for b in boxes)
    assert min(np.diff(centres)) > 100


def test_detector_matches_coco_ground_truth_boxes(detector):
    folder = shared_data(*COCO)
    truth = json.loads((folder / "test_coco.json").read_text())
    # 000000040083: two people; 000000196141: four people with keypoints (plus a 32 px one nobody expects)
    for file_name, expected in (("000000040083.jpg", 2), ("000000196141.jpg", 4)):
        image_id = next(i["id"] for i in truth["images"] if i["file_name"] == file_name)
        gt = [
            PersonBox(x0=x, y0=y, x1=x + w, y1=y + h, score=1.0)
            for a in truth["annotations"]
            if a["image_id"] == image_id and a.get("num_keypoints", 0) > 0
            for x, y, w, h in [a["bbox"]]
        ]
        assert len(gt) == expected
        boxes = detector.detect(read_rgb(folder / file_name))
        matched = [g for g in gt if any(b.iou(g) >= 0.5 for b in boxes)]
        assert len(matched) == expected, (file_name, boxes)
        assert len(boxes) <= expected + 1


def test_detector_finds_nobody_in_rooms_without_people(detector):
    folder = shared_data(*FOX)
    for name in ("0001.jpg", "0021.jpg", "0045.jpg", "0072.jpg", "0103.jpg"):
        assert detector.detect(read_rgb(folder / name)) == [], name


def test_score_threshold_trades_boxes_for_confidence(cache_dir, panoptic_image):
    strict = PersonDetector(DetectorConfig(cache_dir=cache_dir, score_threshold=0.99)).detect(panoptic_image)
    loose = PersonDetector(DetectorConfig(cache_dir=cache_dir, score_threshold=0.3)).detect(panoptic_image)
    assert all(b.score >= 0.99 for b in strict)
    assert len(strict) < len(loose)


def test_detector_rejects_images_it_cannot_use(detector):
    with pytest.raises(ValueError, match="RGB"):
        detector.detect(np.zeros((10, 10), np.uint8))


def test_tiles_cover_a_wide_image_with_overlap():
    tiles = tile_windows(1920, 1080, 1.2)
    assert all(w == h == 1080 for _, _, w, h in tiles)
    assert tiles[0][0] == 0 and tiles[-1][0] + 1080 == 1920
    assert all(b[0] < a[0] + 1080 for a, b in zip(tiles, tiles[1:]))  # neighbours overlap
    assert tile_windows(1000, 1002, 1.2) == []


def test_dilate_mask_grows_by_the_given_radius():
    mask = np.zeros((41, 41), np.uint8)
    mask[20, 20] = 255

    grown = dilate_mask(mask, 5)

    assert grown.dtype == np.uint8 and set(np.unique(grown)) == {0, 255}
    assert grown[20, 25] == 255 and grown[20, 26] == 0  # radius 5 along an axis
    assert grown[24, 23] == 255 and grown[25, 25] == 0  # round, not square
    assert np.array_equal(dilate_mask(mask, 0), mask)
    assert not dilate_mask(np.zeros((5, 5), np.uint8), 3).any()


def test_no_masker_masks_nothing(panoptic_image):
    mask = NoMasker().mask(panoptic_image)
    assert mask.shape == panoptic_image.shape[:2] and mask.dtype == np.uint8 and not mask.any()


def test_box_masker_covers_every_detected_box_plus_the_dilation(cache_dir, panoptic_image):
    masker = BoxMasker(MaskerConfig(detector=DetectorConfig(cache_dir=cache_dir), dilation_px=30))
    mask = masker.mask(panoptic_image)
    boxes = masker.detector.detect(panoptic_image)

    assert mask.shape == panoptic_image.shape[:2] and mask.dtype == np.uint8
    assert len(boxes) == 3
    for b in boxes:
        x0, y0, x1, y1 = int(b.x0), int(b.y0), int(b.x1) - 1, int(b.y1) - 1
        assert mask[y0:y1, x0:x1].min() == 255
        cy = (y0 + y1) // 2
        assert mask[cy, max(x0 - 28, 0)] == 255 and mask[cy, min(x1 + 28, mask.shape[1] - 1)] == 255
    # far from every box: untouched background
    assert mask[:, :100].max() == 0 and mask[:100, :].max() == 0


def test_segmentation_masker_follows_people_inside_the_boxes(cache_dir, panoptic_image):
    config = MaskerConfig(detector=DetectorConfig(cache_dir=cache_dir), dilation_px=10)
    seg_masker = build_masker("segmentation", config)
    assert isinstance(seg_masker, SegmentationMasker)
    seg = seg_masker.mask(panoptic_image) > 0
    box = BoxMasker(config).mask(panoptic_image) > 0
    boxes = seg_masker.detector.detect(panoptic_image)
    seg_masker.close()

    # person pixels only inside the crops around detected boxes (box + margin), dilated
    height, width = seg.shape
    crops = np.zeros_like(seg, np.uint8)
    for b in boxes:
        x0, y0, x1, y1 = crop_window(b, config.segmentation.box_margin, width, height)
        crops[y0:y1, x0:x1] = 255
    assert seg.any()
    assert not (seg & ~(dilate_mask(crops, 10) > 0)).any()
    assert seg.sum() < 0.9 * box.sum()  # tighter than the boxes: background between limbs is free
    for b in boxes:  # the box centres (torsos) are people
        assert seg[int((b.y0 + b.y1) / 2), int((b.x0 + b.x1) / 2)]


def test_segmentation_falls_back_to_the_box_where_it_finds_nobody():
    blank = np.full((200, 300, 3), 128, np.uint8)
    box = PersonBox(x0=100, y0=40, x1=160, y1=180, score=0.9)
    with PersonSegmenter() as segmenter:
        segments = segmenter.segment(blank, [box])
    assert len(segments) == 1 and segments[0].coverage < 0.05

    mask = segments_to_mask(segments, blank.shape[:2], threshold=0.5, min_coverage=0.05)

    assert mask[40:180, 100:160].min() == 255
    assert mask.sum() == 255 * 140 * 60


def test_default_dilation_is_two_percent_of_the_diagonal():
    assert MaskerConfig().dilation_for(1920, 1080) == round(0.02 * np.hypot(1920, 1080))
    assert MaskerConfig(dilation_px=7).dilation_for(1920, 1080) == 7


def test_build_masker_names():
    assert isinstance(build_masker("none"), NoMasker)
    assert isinstance(build_masker("boxes"), BoxMasker)
    with pytest.raises(ValueError, match="unknown masker"):
        build_masker("everything")  # type: ignore[arg-type]
