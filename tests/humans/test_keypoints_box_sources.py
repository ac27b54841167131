"""The 2D front end without models: the person-box detector chosen by name (`KeypointsConfig.box_detector`), and
the check that a person's joints lie on a person mask (`KeypointsConfig.min_mask_share`)."""

from __future__ import annotations

import numpy as np

from shared.contracts.boxes import Box


def test_the_box_detector_is_chosen_by_name_and_its_own_threshold_splits_confident_from_candidates():
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from services.persons.detector import PersonDetector
    from services.persons.yolo_detector import YoloPersonDetector
    from tests.humans.fake_pose import FakePoseGraph

    assert KeypointsConfig().box_detector == "ssdlite"  # the default: the MIT-licensed SSDLite graph
    for name, kind, confident in (("ssdlite", PersonDetector, 0.5), ("yolov8", YoloPersonDetector, 0.25)):
        conf = KeypointsConfig(box_detector=name, min_mask_share=0.0)
        assert conf.box_score_threshold == confident
        kd = KeypointDetector(conf, pose=BlazePoseEstimator(conf.blazepose, graph=FakePoseGraph(lambda *a: None)))
        assert isinstance(kd.detector, kind)  # built lazily: no model is loaded here
        # Down to the border pass's low-score boxes; SSDLite merges those after the rest (its merge floor).
        assert kd.detector.config.score_threshold == min(confident, conf.candidate_score_threshold,
                                                         conf.border_candidate_score)
        if name == "ssdlite":
            assert kd.detector.config.merge_floor == min(confident, conf.candidate_score_threshold)


class _Segmenter:
    """Selfie segmentation stand-in: the person mask is the given frame region (x0, y0, x1, y1)."""

    def __init__(self, region) -> None:
        self.region, self.calls = region, 0

    def segment(self, image_rgb, boxes):
        from services.persons.segmentation import BoxSegment, crop_window

        self.calls += 1
        h, w = image_rgb.shape[:2]
        window = crop_window(boxes[0], 0.15, w, h)
        x0, y0, x1, y1 = window
        yy, xx = np.mgrid[y0:y1, x0:x1]
        rx0, ry0, rx1, ry1 = self.region
        soft = ((xx >= rx0) & (xx < rx1) & (yy >= ry0) & (yy < ry1)).astype(np.float32)
        return [BoxSegment(box=boxes[0], window=window, soft=soft, coverage=float(soft.mean()))]

    def close(self) -> None:
        pass


def test_a_person_whose_joints_are_off_the_person_mask_is_skipped_with_the_share():
    """A figure BlazePose sees in a textured wall: its box is found and its keypoints are confident, but selfie
    segmentation finds no person where its joints are."""
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from tests.humans.fake_pose import FakePoseGraph, landmarks, position_frame, standing
    from tests.humans.test_front_end_units import _Boxes

    body = standing(60, 20, 200)
    box = Box(x0=30, y0=15, x1=90, y1=222)
    for region, kept in (((0, 0, 160, 240), True), ((0, 0, 160, 100), False), ((100, 0, 160, 240), False)):
        conf = KeypointsConfig(min_mask_share=0.5, blazepose_boxes=False, peel_passes=0)
        segmenter = _Segmenter(region)
        kd = KeypointDetector(conf, detector=_Boxes(box), segmenter=segmenter,
                              pose=BlazePoseEstimator(conf.blazepose, graph=FakePoseGraph(lambda *a: landmarks(body))))
        frame = kd.detect(position_frame(160, 240), "figure")
        assert len(frame.people) == int(kept) and segmenter.calls == 1
        if not kept:
            assert "of the keypoints on a person mask" in frame.skipped[0].reason
    # 0 turns the check off: no segmentation is run (on by default, at 0.5).
    assert KeypointsConfig().min_mask_share == 0.5
    conf = KeypointsConfig(min_mask_share=0.0, blazepose_boxes=False, peel_passes=0)
    kd = KeypointDetector(conf, detector=_Boxes(box),
                          pose=BlazePoseEstimator(conf.blazepose, graph=FakePoseGraph(lambda *a: landmarks(body))))
    assert kd.segmenter is None and len(kd.detect(position_frame(160, 240), "figure").people) == 1
