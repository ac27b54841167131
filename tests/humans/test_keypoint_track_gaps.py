"""A low-score detector box that BlazePose scored under the candidate bar, confirmed by the same person found in a
nearby frame of the shot (`KeypointsConfig.track_gaps`), without models: a fake box detector and a fake BlazePose
that see the person as the test says, frame by frame."""

from __future__ import annotations

from shared.contracts.boxes import Box

BODY_BOX = Box(x0=30, y0=15, x1=90, y1=222)


def _setup(names: list[str], found: set[str], candidates: set[str], unboxed: frozenset[str] = frozenset(),
           **gap_settings):
    """The first pass over frames `names` of a keypoint detector seeing the person confidently in `found` frames, as a
    low-score box BlazePose is unsure of (landmark visibility 0.5: under the candidate bar 0.6) in `candidates`, and
    in `unboxed` frames only for BlazePose (no detector box); then what the gap pass needs: the refinder, the reader
    of the frames and the settings."""
    from services.humans.keypoints.config import KeypointsConfig, TrackGapConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from services.persons.detector import ScoredBox
    from tests.humans.fake_pose import FakePoseGraph, landmarks, position_frame, standing

    shown = {"frame": ""}
    body = standing(60, 20, 200)

    def answer(*_):
        name = shown["frame"]
        return landmarks(body, 0.9) if name in found | unboxed else landmarks(body, 0.5) if name in candidates else None

    class Boxes:
        def detect(self, image_rgb):
            name = shown["frame"]
            score = 0.9 if name in found else 0.3 if name in candidates else None
            return [] if score is None else [ScoredBox(**BODY_BOX.model_dump(), score=score)]

    conf = KeypointsConfig(min_mask_share=0.0, blazepose_boxes=False, peel_passes=0, blazepose_tiles=0.0,
                           track_gaps=TrackGapConfig(**gap_settings))
    kd = KeypointDetector(conf, detector=Boxes(), pose=BlazePoseEstimator(conf.blazepose, graph=FakePoseGraph(answer)))
    image = position_frame(160, 240)

    def show(name: str):
        shown["frame"] = name
        return image

    detected, boxes = {}, {}
    for n in names:
        detected[n], boxes[n] = kd.detect_boxed(show(n), n)

    def find(rgb, frame, source, boxes):
        from services.humans.keypoints.gaps import refind

        return refind(kd, rgb, frame, source, boxes, conf.track_gaps)

    return detected, boxes, find, show, conf.track_gaps


def test_a_candidate_box_blazepose_was_unsure_of_is_confirmed_by_the_person_found_nearby_in_its_shot():
    from services.humans.keypoints.gaps import fill_track_gaps

    shot_a = [f"a{k}" for k in range(6)]
    shot_b = ["b0", "b1"]
    # a0: nobody there; a1, a2, a4, a5 and shot b: a candidate box BlazePose is unsure of; a3: found
    found, boxes, find, read, conf = _setup(shot_a + shot_b, {"a3"}, {"a1", "a2", "a4", "a5", "b0", "b1"})
    assert [n for n, f in found.items() if f.people] == ["a3"]
    assert "not confirmed by BlazePose" in found["a2"].skipped[0].reason
    filled, report = fill_track_gaps([shot_a, shot_b], found, boxes, find, read, conf)
    assert [n for n, f in filled.items() if f.people] == ["a1", "a2", "a3", "a4", "a5"]
    assert all(len(filled[n].people) == 1 for n in shot_a[1:])
    assert report.people == 4 and set(report.added) == {"a1", "a2", "a4", "a5"}
    person = filled["a2"].people[0]  # the frame's own box, no longer a skipped detection
    assert person.image == "a2" and person.index == 0 and person.box.iou(BODY_BOX) > 0.9 and 0.4 <= person.score < 0.6
    assert not filled["a2"].skipped and found["a2"].skipped[0].index == 0
    assert not filled["b0"].people and not filled["b1"].people  # nothing is confirmed across a cut
    # forwards a4 (from a3) and a5 (from a4), backwards a2 and a1: one try each; a0 has no box: not even read
    assert report.tries == 4 and report.frames_read == 4


def test_a_person_kept_so_confirms_the_next_frame_and_the_pass_can_be_switched_off():
    from services.humans.keypoints.gaps import fill_track_gaps

    shot = [f"s{k}" for k in range(7)]
    found, boxes, find, read, conf = _setup(shot, {"s6"}, set(shot[:6]), max_gap=2)
    filled, report = fill_track_gaps([shot], found, boxes, find, read, conf)
    assert all(len(filled[n].people) == 1 for n in shot) and report.people == 6
    unchanged, report = fill_track_gaps([shot], found, boxes, find, read, conf.model_copy(update={"enabled": False}))
    assert unchanged == found and report.people == 0 and report.tries == 0


def test_no_box_or_a_box_blazepose_scores_under_the_bar_is_not_confirmed():
    from services.humans.keypoints.gaps import fill_track_gaps

    shot = ["f0", "f1", "f2"]
    # f0: the person is there for BlazePose but no detector box: not confirmed on the nearby box alone; f2: a box
    # BlazePose scores 0.5, under this bar
    found, boxes, find, read, conf = _setup(shot, {"f1"}, {"f2"}, unboxed=frozenset({"f0"}), min_score=0.55)
    filled, report = fill_track_gaps([shot], found, boxes, find, read, conf)
    assert not filled["f0"].people and not filled["f2"].people and report.people == 0 and report.tries == 1
    # a frame whose own detection overlaps the nearby one is not tried at all
    found, boxes, find, read, conf = _setup(shot, {"f0", "f1", "f2"}, set())
    filled, report = fill_track_gaps([shot], found, boxes, find, read, conf)
    assert report.tries == 0 and all(len(f.people) == 1 for f in filled.values())
