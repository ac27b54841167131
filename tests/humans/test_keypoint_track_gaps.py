"""People a frame's box detector missed, carried in from a nearby frame of the same shot (`KeypointsConfig.track_gaps`),
without models: a fake BlazePose that sees the person in the frames where the test says it is there."""

from __future__ import annotations

from shared.contracts.boxes import Box

BODY_BOX = Box(x0=30, y0=15, x1=90, y1=222)


def _setup(present: set[str], detected: set[str], **gap_settings):
    """A keypoint detector whose box detector finds the person only in `detected` frames, BlazePose seeing it in
    `present` ones; the frames and a reader of them."""
    from services.humans.keypoints.config import KeypointsConfig, TrackGapConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from tests.humans.fake_pose import FakePoseGraph, landmarks, position_frame, standing

    shown = {"frame": ""}
    body = landmarks(standing(60, 20, 200))
    graph = FakePoseGraph(lambda *a: body if shown["frame"] in present else None)

    class Boxes:
        def detect(self, image_rgb):
            from services.persons.detector import ScoredBox

            return [ScoredBox(**BODY_BOX.model_dump(), score=0.9)] if shown["frame"] in detected else []

    conf = KeypointsConfig(min_mask_share=0.0, blazepose_boxes=False, peel_passes=0,
                           track_gaps=TrackGapConfig(**gap_settings))
    kd = KeypointDetector(conf, detector=Boxes(), pose=BlazePoseEstimator(conf.blazepose, graph=graph))
    image = position_frame(160, 240)

    def read(name: str):
        shown["frame"] = name
        return image

    return kd, conf, read, graph


def _detected(kd, read, names):
    return {n: kd.detect(read(n), n) for n in names}


def test_a_person_missed_in_frames_of_its_shot_is_carried_in_from_the_frame_that_found_it():
    from services.humans.keypoints.gaps import fill_track_gaps, refind

    shot_a = [f"a{k}" for k in range(6)]
    shot_b = ["b0", "b1"]
    present = set(shot_a[1:]) | set(shot_b)  # a0: the person is not there; shot b: there but never detected
    kd, conf, read, graph = _setup(present, detected={"a3"})
    found = _detected(kd, read, shot_a + shot_b)
    assert [n for n, f in found.items() if f.people] == ["a3"]

    def find(rgb, frame, source):
        return refind(kd, rgb, frame, source, conf.track_gaps)

    filled, report = fill_track_gaps([shot_a, shot_b], found, find, read, conf.track_gaps)
    # a1 is 2 frames from a3, a5 2 after: found directly; a0 is tried (3 frames away) but nobody is there.
    assert [n for n, f in filled.items() if f.people] == ["a1", "a2", "a3", "a4", "a5"]
    assert all(len(filled[n].people) == 1 for n in shot_a[1:])
    assert report.people == 4 and set(report.added) == {"a1", "a2", "a4", "a5"}
    # each added person is a new detection of its frame (its own index), on its own box
    person = filled["a2"].people[0]
    assert person.image == "a2" and person.index == 0 and person.box.iou(BODY_BOX) > 0.9
    assert not filled["b0"].people and not filled["b1"].people  # nothing is carried across a cut
    # forwards a4 (from a3) and a5 (from a4); backwards a2, a1 and a0 (from a1, in vain): one try each
    assert report.tries == 5 and report.frames_read == 5


def test_a_long_gap_is_bridged_by_carrying_a_person_on_and_the_pass_can_be_switched_off():
    from services.humans.keypoints.gaps import fill_track_gaps, refind

    shot = [f"s{k}" for k in range(7)]
    kd, conf, read, _ = _setup(set(shot), detected={"s6"}, max_gap=2)
    found = _detected(kd, read, shot)

    def find(rgb, frame, source):
        return refind(kd, rgb, frame, source, conf.track_gaps)

    filled, report = fill_track_gaps([shot], found, find, read, conf.track_gaps)
    assert all(len(filled[n].people) == 1 for n in shot) and report.people == 6
    off = conf.track_gaps.model_copy(update={"enabled": False})
    unchanged, report = fill_track_gaps([shot], found, find, read, off)
    assert unchanged == found and report.people == 0 and report.tries == 0


def test_a_carried_person_must_pass_the_checks_of_every_detection():
    """BlazePose scoring under the bar on the carried box, or the frame's own detection already on that body: kept
    as it is."""
    from services.humans.keypoints.gaps import fill_track_gaps, refind

    shot = ["f0", "f1"]
    kd, conf, read, _ = _setup(set(shot), detected={"f1"}, min_score=0.95)  # the fake's landmarks: 0.9 visibility
    found = _detected(kd, read, shot)

    def find(rgb, frame, source):
        return refind(kd, rgb, frame, source, conf.track_gaps)

    filled, report = fill_track_gaps([shot], found, find, read, conf.track_gaps)
    assert not filled["f0"].people and report.tries == 1 and report.people == 0
    # a frame whose detection overlaps the carried box is not tried at all
    kd, conf, read, _ = _setup(set(shot), detected=set(shot))
    found = _detected(kd, read, shot)
    filled, report = fill_track_gaps([shot], found, find, read, conf.track_gaps)
    assert report.tries == 0 and all(len(f.people) == 1 for f in filled.values())
