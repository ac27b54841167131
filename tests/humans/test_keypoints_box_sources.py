"""The 2D front end's person-box detector, chosen by name (`KeypointsConfig.box_detector`), without models."""

from __future__ import annotations


def test_the_box_detector_is_chosen_by_name_and_its_own_threshold_splits_confident_from_candidates():
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from services.persons.detector import PersonDetector
    from services.persons.yolo_detector import YoloPersonDetector
    from tests.humans.fake_pose import FakePoseGraph

    assert KeypointsConfig().box_detector == "ssdlite"  # the default: the MIT-licensed SSDLite graph
    for name, kind, confident in (("ssdlite", PersonDetector, 0.5), ("yolov8", YoloPersonDetector, 0.25)):
        conf = KeypointsConfig(box_detector=name)
        assert conf.box_score_threshold == confident
        kd = KeypointDetector(conf, pose=BlazePoseEstimator(conf.blazepose, graph=FakePoseGraph(lambda *a: None)))
        assert isinstance(kd.detector, kind)  # built lazily: no model is loaded here
        assert kd.detector.config.score_threshold == min(confident, conf.candidate_score_threshold)
