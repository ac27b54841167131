"""The front end's pieces without models: masked crops, the ownership check, the left/right checks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.humans import skeleton
from services.humans.keypoints.crops import (
    NEUTRAL_GREY,
    masked_crop,
    ownership_problem,
    square_window,
    tile_grid,
)
from services.humans.keypoints.laterality import (
    PARTS,
    LateralityConfig,
    TrackMemory,
    fix_laterality,
    flip_parts,
)
from shared.contracts.boxes import Box, ScoredBox
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints

# An upright person facing the camera, 200 px tall: the person's left on the image right (+x).
_FRONT = {
    "nose": (100, 20), "left_eye": (105, 15), "right_eye": (95, 15), "left_ear": (112, 18), "right_ear": (88, 18),
    "left_shoulder": (125, 50), "right_shoulder": (75, 50), "left_elbow": (135, 85), "right_elbow": (65, 85),
    "left_wrist": (140, 115), "right_wrist": (60, 118), "left_hip": (115, 120), "right_hip": (85, 120),
    "left_knee": (118, 160), "right_knee": (82, 160), "left_ankle": (120, 200), "right_ankle": (80, 200),
    "left_big_toe": (126, 206), "right_big_toe": (74, 206), "left_small_toe": (124, 206),
    "right_small_toe": (76, 206), "left_heel": (118, 204), "right_heel": (82, 204),
}


def person(shift=(0.0, 0.0), box=None) -> PersonKeypoints:
    xy = np.array([_FRONT[n] for n in skeleton.JOINT_INDEX], float) + np.array(shift)
    return PersonKeypoints(joints=xy.tolist(), confidence=[0.9] * skeleton.NUM_JOINTS,
                           box=box or Box(x0=xy[:, 0].min() - 10 + 0, y0=xy[:, 1].min() - 10, x1=xy[:, 0].max() + 10,
                                          y1=xy[:, 1].max() + 10), score=0.9)


def test_masked_crop_greys_the_other_people_but_not_the_own_box():
    image = np.full((100, 200, 3), 10, np.uint8)
    own, other = Box(x0=40, y0=10, x1=100, y1=90), Box(x0=80, y0=20, x1=160, y1=95)
    window = square_window(own, 0.5, 200, 100, 16)
    crop = masked_crop(image, window, own, [other])
    x0, y0 = window[:2]
    assert (crop[50 - y0, 90 - x0] == 10).all()  # inside both boxes: the own person's pixels are kept
    assert (crop[50 - y0, 120 - x0] == NEUTRAL_GREY).all()  # the neighbour, outside the own box
    assert (image == 10).all()  # the frame itself is untouched


def test_a_whole_frame_crop_with_nobody_to_mask_is_the_frame_and_the_frame_is_never_greyed():
    image = np.arange(100 * 200 * 3, dtype=np.uint32).astype(np.uint8).reshape(100, 200, 3)
    everything = Box(x0=0, y0=0, x1=200, y1=100)
    assert masked_crop(image, (0, 0, 200, 100), everything, []) is image  # the pose model copies what it is given
    part = masked_crop(image, (10, 10, 60, 60), everything, [])
    assert part.flags.c_contiguous and (part == image[10:60, 10:60]).all() and part.base is not image
    greyed = masked_crop(image, (0, 0, 200, 100), Box(x0=0, y0=0, x1=50, y1=50), [Box(x0=100, y0=0, x1=150, y1=50)])
    assert (greyed[10, 120] == NEUTRAL_GREY).all() and (image[10, 120] != NEUTRAL_GREY).any()


def test_ownership_check_refuses_keypoints_of_the_neighbour():
    p = person()
    own = Box(x0=60, y0=0, x1=140, y1=215)
    assert ownership_problem(p.xy(), p.conf(), own, [], 0.25, 0.8) is None
    far = Box(x0=400, y0=0, x1=480, y1=215)
    assert "inside the person's box" in ownership_problem(p.xy(), p.conf(), far, [], 0.25, 0.8)
    # A wide own box that also covers the neighbour, whose box holds the body's centre more closely.
    wide = Box(x0=-100, y0=0, x1=400, y1=215)
    neighbour = Box(x0=60, y0=0, x1=140, y1=215)
    assert "another person" in ownership_problem(p.xy(), p.conf(), wide, [neighbour], 0.25, 0.8)


def test_a_skeleton_swapped_against_its_track_is_swapped_back():
    config = LateralityConfig()
    before = person()
    now = person(shift=(3.0, 1.0))
    swapped = flip_parts(now, ["face", "arms", "legs"])
    fixed = fix_laterality(KeypointFrame(image="f", people=[swapped]), [before], config).people[0]
    assert np.allclose(fixed.xy(), now.xy())
    # Legs alone swapped (the upper body right): only the legs are swapped back.
    legs = flip_parts(now, ["legs"])
    fixed = fix_laterality(KeypointFrame(image="f", people=[legs]), [before], config).people[0]
    assert np.allclose(fixed.xy(), now.xy())
    # Without a track nothing tells a whole-body swap from a person facing away: kept as it is.
    alone = fix_laterality(KeypointFrame(image="f", people=[swapped]), [], config).people[0]
    assert np.allclose(alone.xy(), swapped.xy())


def test_a_side_view_is_not_taken_for_a_swap():
    before = person()
    xy = before.xy()
    for left, right in [pair for pairs in PARTS.values() for pair in pairs]:
        xy[[left, right]] = xy[[left, right]].mean(0) + np.array([[1.0, 0.0], [-1.0, 0.0]])
    side = before.model_copy(update={"joints": xy.tolist()})
    out = fix_laterality(KeypointFrame(image="f", people=[flip_parts(side, ["arms", "legs"])]), [side], LateralityConfig())
    assert len(out.people) == 1  # left and right 2 px apart: no evidence, no change, no drop
    assert np.allclose(out.people[0].xy(), flip_parts(side, ["arms", "legs"]).xy())


def test_shoulders_and_hips_disagreeing_is_dropped_with_a_reason_and_a_lone_face_is_unseen():
    legs_swapped = flip_parts(person(), ["legs"])
    out = fix_laterality(KeypointFrame(image="f", people=[legs_swapped]), [], LateralityConfig())
    assert out.people == [] and "shoulders and hips" in out.skipped[0].reason
    face_swapped = flip_parts(person(), ["face"])
    out = fix_laterality(KeypointFrame(image="f", people=[face_swapped]), [], LateralityConfig())
    assert len(out.people) == 1 and (out.people[0].conf()[1:5] == 0).all()  # eyes and ears unseen
    assert out.people[0].conf()[0] > 0 and out.people[0].conf()[5] > 0  # the nose and the body kept
    off = LateralityConfig(facing=False)
    assert len(fix_laterality(KeypointFrame(image="f", people=[legs_swapped]), [], off).people) == 1


def test_track_memory_keeps_a_person_missing_for_max_gap_frames_and_no_longer():
    memory = TrackMemory(max_gap=2)
    memory.update([person()], 0.3)
    assert len(memory.recent()) == 1  # seen in the previous frame
    memory.update([], 0.3)
    memory.update([], 0.3)
    assert len(memory.recent()) == 1  # missing for 2 frames: still compared with
    memory.update([], 0.3)
    assert memory.recent() == []  # missing for 3
    none = TrackMemory(max_gap=0)
    none.update([person()], 0.3)
    assert len(none.recent()) == 1
    none.update([], 0.3)
    assert none.recent() == []


# A box on one person's legs (BlazePose sees more of the body than the box), beside a neighbour.
_LEGS_BOX, _NEIGHBOUR = Box(x0=60, y0=150, x1=100, y1=210), Box(x0=130, y0=40, x1=190, y1=215)
_LEGS = {"left_hip": (72, 152), "right_hip": (88, 152), "left_knee": (72, 180), "right_knee": (88, 180),
         "left_ankle": (72, 205), "right_ankle": (88, 205), "left_heel": (73, 207), "right_heel": (87, 207),
         "left_foot": (70, 209), "right_foot": (90, 209)}


def _estimator(upper: dict):
    from services.humans.keypoints.config import MediapipeConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from tests.humans.fake_pose import FakePoseGraph, landmarks

    # The landmarks not named are low-visibility guesses in the far corner.
    graph = FakePoseGraph(lambda crop, x0, y0: landmarks({**_LEGS, **upper}, rest=(5, 235), rest_visibility=0.01))
    return BlazePoseEstimator(MediapipeConfig(), graph=graph), graph


_OWN_UPPER = {"nose": (80, 112), "left_eye": (82, 110), "right_eye": (78, 110), "left_ear": (84, 112),
                 "right_ear": (76, 112), "left_shoulder": (68, 122), "right_shoulder": (92, 122),
                 "left_elbow": (62, 135), "right_elbow": (98, 135), "left_wrist": (60, 148), "right_wrist": (100, 148)}


def test_a_legs_box_keeps_its_own_body_after_the_regrow():
    from tests.humans.fake_pose import position_frame

    estimator, graph = _estimator(_OWN_UPPER)
    found = estimator.estimate_person(position_frame(240, 240), _LEGS_BOX, [_NEIGHBOUR])
    assert isinstance(found, PersonKeypoints), found
    assert len(graph.crops) == 2  # the box's crop, then the crop re-grown to the whole body
    assert np.allclose(found.xy()[skeleton.JOINT_INDEX["nose"]], (80, 112), atol=1.0)
    assert found.box.y0 <= 112 and found.box.x1 < _NEIGHBOUR.x0  # the body's box: up to the head, not the corner
    assert all(graph.greyed(k, _NEIGHBOUR.as_array()) for k in range(2))  # the body's extent stops short of it
    # A wide box behind holding the body's centre: the centre is nearer the body's own extent than that
    # box's centre (it is far from the legs box's centre, which must not count).
    behind = Box(x0=30, y0=100, x1=230, y1=215)
    estimator, _ = _estimator(_OWN_UPPER)
    assert isinstance(estimator.estimate_person(position_frame(240, 240), _LEGS_BOX, [behind]), PersonKeypoints)


def test_a_legs_box_does_not_take_the_neighbours_torso_after_the_regrow():
    """BlazePose joins the box's legs with the neighbour's upper body: the ownership check against the legs box
    refuses the result."""
    from shared.contracts.keypoints import SkippedDetection
    from tests.humans.fake_pose import position_frame

    on_neighbour = {"nose": (160, 50), "left_eye": (162, 48), "right_eye": (158, 48), "left_ear": (165, 50),
                    "right_ear": (155, 50), "left_shoulder": (145, 75), "right_shoulder": (175, 75),
                    "left_elbow": (142, 100), "right_elbow": (178, 100), "left_wrist": (140, 120),
                    "right_wrist": (180, 120)}
    estimator, graph = _estimator(on_neighbour)
    found = estimator.estimate_person(position_frame(240, 240), _LEGS_BOX, [_NEIGHBOUR])
    assert isinstance(found, SkippedDetection) and "inside the person's box" in found.reason
    assert graph.greyed(0, _NEIGHBOUR.as_array())  # the first crop greys the neighbour


class _Boxes:
    """A person detector that finds the boxes it is given."""

    def __init__(self, *boxes: Box) -> None:
        self.boxes = [ScoredBox(**b.model_dump(), score=0.9) for b in boxes]

    def detect(self, image_rgb):
        return self.boxes


def _keypoint_detector(boxes: _Boxes, answer, **settings):
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from tests.humans.fake_pose import FakePoseGraph

    conf = KeypointsConfig.model_validate({"min_mask_share": 0.0, **settings})  # no segmentation model here
    graph = FakePoseGraph(answer)
    return KeypointDetector(conf, detector=boxes, pose=BlazePoseEstimator(conf.blazepose, graph=graph)), graph


def test_a_frame_with_nobody_runs_blazepose_on_the_whole_frame_once():
    from tests.humans.fake_pose import position_frame

    detector, graph = _keypoint_detector(_Boxes(), lambda crop, x0, y0: None, blazepose_tiles=0.0)
    frame = detector.detect(position_frame(200, 120), "empty")
    assert frame.people == []
    # One whole-frame estimate: both crop margins give the whole frame, run once; not repeated by the first peel pass.
    assert (len(graph.crops), detector.timing.peel_runs) == (1, 0)


def test_peel_passes_find_the_person_no_box_covers_and_are_counted():
    """A detector box on one person (left); the person on the right has none. The first peel pass masks the
    left person and finds the right one, confirmed on its own crop; the second finds nobody."""
    from tests.humans.fake_pose import landmarks, position_frame, shown, standing

    left, right = standing(50, 20, 200), standing(180, 25, 190)

    def answer(crop, x0, y0):  # BlazePose answers with one person: the left one where it is shown
        for body in (left, right):
            if shown(crop, x0, y0, body["left_hip"]):
                return landmarks(body)
        return None

    detector, _ = _keypoint_detector(_Boxes(Box(x0=20, y0=15, x1=82, y1=222)), answer, blazepose_tiles=0.0)
    frame = detector.detect(position_frame(240, 240), "two")
    assert len(frame.people) == 2
    found = max(frame.people, key=lambda p: p.xy()[0, 0])
    assert np.allclose(found.xy()[skeleton.JOINT_INDEX["nose"]], right["nose"], atol=1.0)
    t = detector.timing
    assert (t.peel_runs, t.peel_crops, t.peel_people) == (2, 1, 1)


def test_blazepose_tiles_find_a_small_person_no_box_covers_but_not_a_figure_small_in_its_tile():
    """A detector box on the large person (left); the small one (right) has none, and the whole-frame BlazePose run
    sees the large one only. A tile holding the small person finds it (confirmed on its own crop); a figure under
    `min_extent_share` of the tile is refused. Off: the small person is not found."""
    from tests.humans.fake_pose import landmarks, position_frame, shown, standing

    def detect(small_height: float, **settings):
        large, small = standing(40, 10, 140), standing(200, 70, small_height)

        def answer(crop, x0, y0):  # one person: the large one where its hip is shown, else the small one
            for body in (large, small):
                if shown(crop, x0, y0, body["left_hip"]) and shown(crop, x0, y0, body["nose"]):
                    return landmarks(body)
            return None

        detector, _ = _keypoint_detector(_Boxes(Box(x0=15, y0=5, x1=65, y1=152)), answer, peel_passes=0, **settings)
        return detector.detect(position_frame(240, 160), "small"), detector.timing, small

    frame, timing, small = detect(60, blazepose_tiles=0.67)
    assert len(frame.people) == 2 and timing.tile_people == 1 and timing.tile_runs == len(
        tile_grid(240, 160, round(0.67 * 160), 0.5))
    found = max(frame.people, key=lambda p: p.xy()[0, 0])
    assert found.index == 1  # after the one detector box
    assert np.allclose(found.xy()[skeleton.JOINT_INDEX["nose"]], small["nose"], atol=1.0)
    assert len(detect(20, blazepose_tiles=0.67)[0].people) == 1  # 20 px in a 107 px tile: a figure in a texture
    assert len(detect(60, blazepose_tiles=0.0)[0].people) == 1


def test_tile_grid_covers_the_image_with_overlapping_squares():
    tiles = tile_grid(640, 360, 240, 0.5)
    assert {(x1 - x0, y1 - y0) for x0, y0, x1, y1 in tiles} == {(240, 240)}
    assert (min(t[0] for t in tiles), max(t[2] for t in tiles), min(t[1] for t in tiles), max(t[3] for t in tiles)) == (
        0, 640, 0, 360)
    xs = sorted({t[0] for t in tiles})
    assert all(b - a <= 120 for a, b in itertools.pairwise(xs))  # neighbours overlap by half a side at least
    # A side larger than the image: its shorter side.
    assert tile_grid(100, 80, 240, 0.5) == [(0, 0, 80, 80), (20, 0, 100, 80)]
    # Tiny frames: no window twice, none empty.
    assert tile_grid(2, 2, 1, 0.5) == [(0, 0, 1, 1), (1, 0, 2, 1), (0, 1, 1, 2), (1, 1, 2, 2)]
    assert tile_grid(3, 1, 0, 0.5) == []


def test_tiles_are_off_or_sized_and_the_ingest_masker_keeps_them_off_under_any_override():
    from pydantic import ValidationError

    from services.humans.keypoints.config import KeypointsConfig
    from services.ingest.config import IngestConfig

    for share in (0.001, 0.1):
        with pytest.raises(ValidationError, match="blazepose_tiles"):
            KeypointsConfig(blazepose_tiles=share)
    with pytest.raises(ValidationError):
        KeypointsConfig(blazepose_tile_overlap=0.99)
    assert KeypointsConfig().blazepose_tiles == 0.67 and KeypointsConfig(blazepose_tiles=0).blazepose_tiles == 0
    assert IngestConfig().keypoints.blazepose_tiles == 0.0
    assert IngestConfig.model_validate({"keypoints": {"min_mask_share": 0.2}}).keypoints.blazepose_tiles == 0.0
    assert IngestConfig.model_validate({"keypoints": {"blazepose_tiles": 0.5}}).keypoints.blazepose_tiles == 0.5


def test_a_low_score_box_is_kept_only_when_blazepose_is_confident_in_it():
    from tests.humans.fake_pose import landmarks, position_frame, standing

    body = standing(60, 20, 200)
    for visibility, kept in ((0.4, False), (0.9, True)):
        detector, _ = _keypoint_detector(
            _Boxes(), lambda crop, x0, y0, v=visibility: landmarks(body, v), blazepose_boxes=False, peel_passes=0)
        detector.detector.boxes = [ScoredBox(x0=30, y0=15, x1=90, y1=222, score=0.3)]  # a candidate: 0.2 <= 0.3 < 0.5
        frame = detector.detect(position_frame(160, 240), "candidate")
        assert len(frame.people) == int(kept)
        if not kept:
            assert "low-score box not confirmed" in frame.skipped[0].reason


def test_a_body_blazepose_finds_no_face_of_is_found_by_the_landmark_model_alone():
    """A box on a body whose head the frame cuts: BlazePose (detector first) finds no one at either crop margin;
    the landmark model alone, on a square around the box that reaches above the image (padded grey), finds the
    body, and the joints outside the image are dropped."""
    from services.humans.keypoints.config import MediapipeConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from shared.contracts.keypoints import SkippedDetection
    from tests.humans.fake_pose import (
        FakePoseGraph,
        landmarks,
        position_frame,
        standing,
    )

    box, body = Box(x0=60, y0=0, x1=140, y1=150), standing(100, -20, 220)  # head above the frame's top
    config = MediapipeConfig(landmark_margins=(0.125, 0.5))
    pose, alone = FakePoseGraph(lambda crop, x0, y0: None), FakePoseGraph(lambda crop, x0, y0: landmarks(body))
    found = BlazePoseEstimator(config, graph=pose, landmarks=alone).estimate_person(position_frame(240, 240), box, [])
    assert isinstance(found, PersonKeypoints), found
    assert len(pose.crops) == len(config.crop_margins) and len(alone.crops) == 1
    crop = alone.crops[0]
    assert crop.shape == (188, 188, 3) and (crop[0] == NEUTRAL_GREY).all()  # 1.25 x the box's side, above: grey
    conf = found.conf()
    assert conf[skeleton.JOINT_INDEX["nose"]] == 0 and conf[skeleton.JOINT_INDEX["left_hip"]] > 0
    assert np.allclose(found.xy()[skeleton.JOINT_INDEX["left_hip"]], body["left_hip"], atol=1.0)
    # Without the landmark model (or with no margins for it) the box yields no one, with the reason.
    for estimator in (BlazePoseEstimator(config, graph=pose),
                      BlazePoseEstimator(config.model_copy(update={"landmark_margins": ()}), graph=pose, landmarks=alone)):
        skipped = estimator.estimate_person(position_frame(240, 240), box, [])
        assert isinstance(skipped, SkippedDetection) and "found no person" in skipped.reason


def test_a_small_figure_blazepose_sees_in_a_large_box_is_not_the_boxs_person():
    from services.humans.keypoints.config import MediapipeConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from shared.contracts.keypoints import SkippedDetection
    from tests.humans.fake_pose import (
        FakePoseGraph,
        landmarks,
        position_frame,
        standing,
    )

    box = Box(x0=20, y0=20, x1=220, y1=220)
    for height, kept in ((40, False), (150, True)):  # the figure spans 19 % or 71 % of the box's side
        graph = FakePoseGraph(lambda crop, x0, y0, h=height: landmarks(standing(120, 60, h)))
        found = BlazePoseEstimator(MediapipeConfig(), graph=graph).estimate_person(position_frame(240, 240), box, [])
        assert isinstance(found, PersonKeypoints) == kept, found
        if not kept:
            assert isinstance(found, SkippedDetection) and "span only 19%" in found.reason


def test_a_small_person_found_on_the_whole_frame_is_kept():
    """The joints' extent is checked against a person's box, never against the whole frame that BlazePose is also
    run on: a person a fifth of the frame's height, whom no detector box covers, is kept."""
    from tests.humans.fake_pose import landmarks, position_frame, standing

    body = standing(120, 100, 50)
    detector, _ = _keypoint_detector(_Boxes(), lambda crop, x0, y0: landmarks(body))
    frame = detector.detect(position_frame(240, 240), "small")
    assert len(frame.people) == 1, frame.skipped
    assert np.allclose(frame.people[0].xy()[skeleton.JOINT_INDEX["nose"]], body["nose"], atol=1.0)


def _border_detector(boxes, answer, **settings):
    """`_keypoint_detector` with a landmark model alone that answers `answer` too, BlazePose's own pass finding no
    one (its person detector needs a face) and no whole-frame, tile or peel passes."""
    from services.humans.keypoints.config import KeypointsConfig
    from services.humans.keypoints.mediapipe import BlazePoseEstimator
    from services.humans.keypoints.sources import KeypointDetector
    from tests.humans.fake_pose import FakePoseGraph

    conf = KeypointsConfig.model_validate({"min_mask_share": 0.0, "blazepose_boxes": False, "peel_passes": 0,
                                           "blazepose_tiles": 0.0, **settings})
    alone = FakePoseGraph(answer)
    pose = BlazePoseEstimator(conf.blazepose, graph=FakePoseGraph(lambda crop, x0, y0: None), landmarks=alone)
    return KeypointDetector(conf, detector=boxes, pose=pose), alone


def test_a_box_cut_by_the_image_border_is_found_by_the_border_pass_and_a_box_inside_is_not_tried():
    """A close-up cut at the chest by the bottom border: BlazePose's own pass finds no one; the border pass (the
    landmark model alone on a window padded grey past the border) finds the body and keeps the joints in the frame.
    The same box away from the border is not tried; without the pass the box yields no one."""
    from tests.humans.fake_pose import landmarks, position_frame, standing

    frame = position_frame(240, 160)
    cut = Box(x0=70, y0=20, x1=170, y1=160)  # reaches the bottom: the body (head at 20, 400 px tall) goes on below
    detector, alone = _border_detector(_Boxes(cut), lambda crop, x0, y0: landmarks(standing(120, 20, 400)))
    found = detector.detect(frame, "cut")
    assert [p.index for p in found.people] == [0] and detector.timing.border_people == 1
    p = found.people[0]
    assert p.conf()[skeleton.JOINT_INDEX["nose"]] > 0 and p.conf()[skeleton.JOINT_INDEX["left_knee"]] == 0
    assert (alone.crops[0] == NEUTRAL_GREY).all(-1)[-1].all()  # the window's rows past the border: grey

    inside = Box(x0=70, y0=20, x1=170, y1=140)
    detector, alone = _border_detector(_Boxes(inside), lambda crop, x0, y0: landmarks(standing(120, 20, 400)))
    assert detector.detect(frame, "inside").people == [] and alone.crops == []
    detector, alone = _border_detector(_Boxes(cut), lambda crop, x0, y0: landmarks(standing(120, 20, 400)),
                                       blazepose={"border_landmark_margins": []})
    assert detector.detect(frame, "off").people == [] and alone.crops == []


def test_the_border_pass_refuses_a_body_fitted_whole_inside_the_frame():
    """The face on the belly: the landmark model fits a whole body into the part of a cut body left in the frame
    (every joint inside it), which is no body the border cuts."""
    from tests.humans.fake_pose import landmarks, position_frame, standing

    cut = Box(x0=70, y0=20, x1=170, y1=160)
    detector, alone = _border_detector(_Boxes(cut), lambda crop, x0, y0: landmarks(standing(120, 25, 130)))
    frame = detector.detect(position_frame(240, 160), "whole")
    assert frame.people == [] and len(alone.crops) == 2  # both margins tried
    assert detector.timing.border_tries == 1


def test_a_low_score_box_at_the_border_goes_to_the_border_pass_only():
    """A box under the candidates' bar (0.2) but over `border_candidate_score` (0.05) reaching the border is tried by
    the border pass, with an index after the other detections; the same score inside the frame is dropped."""
    from tests.humans.fake_pose import landmarks, position_frame, standing

    answer = lambda crop, x0, y0: landmarks(standing(120, 20, 400))  # noqa: E731
    frame = position_frame(240, 160)
    for box, kept in ((Box(x0=70, y0=20, x1=170, y1=159), True), (Box(x0=70, y0=20, x1=170, y1=120), False)):
        boxes = _Boxes()
        boxes.boxes = [ScoredBox(**box.model_dump(), score=0.1)]
        detector, _ = _border_detector(boxes, answer)
        found = detector.detect(frame, "low")
        assert [p.index for p in found.people] == ([0] if kept else [])
    boxes.boxes = [ScoredBox(x0=70, y0=20, x1=170, y1=159, score=0.1)]
    detector, alone = _border_detector(boxes, answer, border_candidate_score=None)
    assert detector.detect(frame, "none").people == [] and alone.crops == []


def test_with_no_candidates_a_low_score_border_box_is_tried_once_by_the_border_pass_alone():
    """candidate_score_threshold None means no candidates: a box at 0.1 reaching the border is not a candidate (not
    tried by the crop path) and is tried once, by the border pass, with the index after the detections."""
    from tests.humans.fake_pose import landmarks, position_frame, standing

    boxes = _Boxes()
    boxes.boxes = [ScoredBox(x0=70, y0=20, x1=170, y1=159, score=0.1)]
    detector, alone = _border_detector(boxes, lambda crop, x0, y0: landmarks(standing(120, 20, 400)),
                                       candidate_score_threshold=None)
    assert detector.boxes(position_frame(240, 160)).boxes == []  # no candidate
    found = detector.detect(position_frame(240, 160), "no candidates")
    assert [p.index for p in found.people] == [0] and detector.timing.border_tries == 1


def test_low_score_boxes_never_displace_the_boxes_over_the_merge_floor():
    """SSDLite's merge takes whole-frame boxes before tile fragments: a whole-frame box asked for at 0.05 would drop
    a tile's confident fragment of the same body, unless it lies under `merge_floor`."""
    from services.persons.detector import DetectorConfig, PersonBox, PersonDetector

    weak, fragment = PersonBox(x0=0, y0=0, x1=100, y1=200, score=0.06), PersonBox(x0=0, y0=10, x1=100, y1=200, score=0.9)
    merged = PersonDetector(DetectorConfig(score_threshold=0.05))._merge([(weak, False), (fragment, True)])
    assert merged == [weak]
    floored = PersonDetector(DetectorConfig(score_threshold=0.05, merge_floor=0.2))._merge([(weak, False), (fragment, True)])
    assert floored == [fragment]


def test_border_options_are_bounded_only_where_the_border_pass_runs():
    from pydantic import ValidationError

    from services.humans.keypoints.config import KeypointsConfig

    with pytest.raises(ValidationError, match="border_candidate_score"):
        KeypointsConfig(candidate_score_threshold=0.05)  # the border pass's boxes (from 0.05) would be candidates
    KeypointsConfig(candidate_score_threshold=0.05, blazepose={"border_landmark_margins": []})  # no border pass
    for bad in ({"border_min_beyond": 22}, {"border_landmark_margins": [0.0]}):
        with pytest.raises(ValidationError):
            KeypointsConfig(blazepose=bad)
