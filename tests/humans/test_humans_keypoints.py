"""Skeleton tables and keypoint parsers: good files parse, bad input is an InputError or a skipped detection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.humans.humans_synth import POSE2SIM_TRIAL
from services.humans import skeleton
from shared.contracts.boxes import Box
from services.humans.keypoints.config import ParseConfig
from shared.contracts.keypoints import PersonKeypoints
from services.humans.keypoints.io import detect_openpose_layout, parse_coco, parse_coco_dict, parse_openpose, parse_openpose_dict, parse_openpose_folder
from shared.errors import InputError


def test_tables_cover_the_skeleton():
    assert skeleton.NUM_JOINTS == 23
    for name, table in skeleton.SOURCE_TABLES.items():
        assert len(table) == 23, name
        assert max(table) < skeleton.SOURCE_SIZES[name], name
    assert skeleton.FROM_BODY25[skeleton.JOINT_INDEX["left_shoulder"]] == 5
    assert skeleton.FROM_BODY25B[skeleton.JOINT_INDEX["right_heel"]] == 24
    assert skeleton.FROM_BLAZEPOSE33[skeleton.JOINT_INDEX["left_small_toe"]] == -1
    assert [skeleton.FLIP[skeleton.FLIP[i]] for i in range(23)] == list(range(23))


def _body25_person(shift: float = 0.0) -> list[float]:
    """A standing BODY_25 person: neck between shoulders, mid-hip between hips."""
    pts = np.zeros((25, 3))
    pts[:, 2] = 0.9
    xy = {0: (100, 50), 1: (100, 80), 2: (80, 80), 3: (70, 120), 4: (65, 160), 5: (120, 80), 6: (130, 120),
          7: (135, 160), 8: (100, 170), 9: (88, 170), 10: (88, 240), 11: (88, 300), 12: (112, 170),
          13: (112, 240), 14: (112, 300), 15: (95, 45), 16: (105, 45), 17: (90, 50), 18: (110, 50),
          19: (118, 310), 20: (122, 308), 21: (110, 305), 22: (82, 310), 23: (78, 308), 24: (90, 305)}
    for k, (x, y) in xy.items():
        pts[k, :2] = (x + shift, y)
    return pts.reshape(-1).tolist()


def _body25b_from_body25(flat: list[float]) -> list[float]:
    b25 = np.asarray(flat).reshape(25, 3)
    out = np.zeros((25, 3))
    for j, src in enumerate(skeleton.FROM_BODY25):
        out[skeleton.FROM_BODY25B[j]] = b25[src]
    out[17] = b25[1]  # upper neck ~ neck
    out[18] = b25[0] + [0, -30, 0]  # head top above the nose
    return out.reshape(-1).tolist()


def test_openpose_body25_and_body25b_are_told_apart(tmp_path):
    b25 = _body25_person()
    f1 = tmp_path / "a.json"
    f1.write_text(json.dumps({"people": [{"pose_keypoints_2d": b25}]}))
    frame = parse_openpose(f1)
    assert frame.people[0].source == "body25"
    f2 = tmp_path / "b.json"
    f2.write_text(json.dumps({"people": [{"pose_keypoints_2d": _body25b_from_body25(b25)}]}))
    frame_b = parse_openpose(f2)
    assert frame_b.people[0].source == "body25b"
    np.testing.assert_allclose(frame.people[0].xy(), frame_b.people[0].xy())
    # The person's left shoulder is BODY_25 joint 5.
    assert frame.people[0].xy()[skeleton.JOINT_INDEX["left_shoulder"]].tolist() == [120, 80]


def test_openpose_bad_detections_are_skipped_with_reasons():
    good = _body25_person()
    nan_joint = list(good)
    nan_joint[3 * 4] = float("nan")  # right wrist x
    data = {"people": [
        {"pose_keypoints_2d": [float("nan")] * 75},
        {"pose_keypoints_2d": [1.0, 2.0]},
        {"face_keypoints_2d": []},
        {"pose_keypoints_2d": [0.0] * 75},
        {"pose_keypoints_2d": ["a"] * 75},
        {"pose_keypoints_2d": nan_joint},
        {"pose_keypoints_2d": [v if i < 9 else 0.0 for i, v in enumerate(good)]},  # 3 joints only
    ]}
    frame = parse_openpose_dict(data, layout="body25")
    assert len(frame.people) == 1
    kept = frame.people[0]
    assert kept.index == 5 and kept.confidence[skeleton.JOINT_INDEX["right_wrist"]] == 0.0
    reasons = {s.index: s.reason for s in frame.skipped}
    assert set(reasons) == {0, 1, 2, 3, 4, 6}
    assert "expected 75" in reasons[1] and "no pose_keypoints_2d" in reasons[2]
    assert "zero confidence" in reasons[0] and "zero confidence" in reasons[3]
    assert "only 2 usable joints" in reasons[6]  # nose, right shoulder (the neck is not a skeleton joint)


@pytest.mark.parametrize("content", ["not json", json.dumps({"people": 3}), json.dumps([1, 2])])
def test_openpose_bad_files_raise_input_error(tmp_path, content):
    f = tmp_path / "bad.json"
    f.write_text(content)
    with pytest.raises(InputError):
        parse_openpose(f)


def test_missing_files_raise_input_error(tmp_path):
    with pytest.raises(InputError):
        parse_openpose(tmp_path / "none.json")
    with pytest.raises(InputError):
        parse_openpose_folder(tmp_path)
    with pytest.raises(InputError):
        parse_coco(tmp_path / "none.json")


def test_coco_dataset_results_and_wholebody_feet():
    kp = np.zeros((17, 3))
    kp[:, 0] = np.arange(17) * 10 + 5
    kp[:, 1] = np.arange(17) * 20 + 5
    kp[:, 2] = 2
    kp[3, 2] = 1
    kp[4] = 0
    foot = np.array([[1, 2, 2], [3, 4, 2], [5, 6, 2], [7, 8, 2], [9, 10, 2], [11, 12, 0]], float)
    data = {
        "images": [{"id": 7, "file_name": "a.jpg"}, {"id": 8, "file_name": "empty.jpg"}],
        "annotations": [
            {"image_id": 7, "keypoints": kp.reshape(-1).tolist(), "bbox": [0, 0, 200, 400], "foot_kpts": foot.reshape(-1).tolist()},
            {"image_id": 7, "keypoints": [1, 2, 3]},
            {"image_id": 7, "keypoints": [0] * 51},
        ],
    }
    frames = {f.image: f for f in parse_coco_dict(data)}
    a = frames["a.jpg"]
    assert len(a.people) == 1 and len(a.skipped) == 2 and frames["empty.jpg"].people == []
    p = a.people[0]
    assert p.box.height == 400
    assert p.confidence[3] == ParseConfig().coco_occluded_confidence and p.confidence[4] == 0.0
    assert p.xy()[skeleton.JOINT_INDEX["left_small_toe"]].tolist() == [3, 4]
    assert p.confidence[skeleton.JOINT_INDEX["right_heel"]] == 0.0
    results = [{"image_id": 1, "keypoints": np.c_[kp[:, :2], np.full(17, 0.7)].reshape(-1).tolist(), "score": 0.9}]
    r = parse_coco_dict(results)[0].people[0]
    assert r.confidence[0] == pytest.approx(0.7) and r.confidence[20] == 0.0
    with pytest.raises(InputError):
        parse_coco_dict({"images": []})


def test_person_keypoints_validation():
    good = dict(joints=[[0.0, 0.0]] * 23, confidence=[0.5] * 23, box=Box(x0=0, y0=0, x1=1, y1=1), score=0.5)
    PersonKeypoints(**good)
    for bad in ({"joints": [[0.0, 0.0]] * 22}, {"confidence": [2.0] * 23}, {"joints": [[float("nan"), 0.0]] * 23}):
        with pytest.raises(ValueError):
            PersonKeypoints(**{**good, **bad})
    with pytest.raises(ValueError):
        Box(x0=1, y0=0, x1=0, y1=1)


def test_pose2sim_body25b_folder():
    folder = POSE2SIM_TRIAL / "pose" / "cam01_json"
    if not folder.is_dir():
        pytest.skip(f"pose2sim_lab data absent ({folder})")
    frames = parse_openpose_folder(folder)
    assert len(frames) == 100
    assert {p.source for f in frames for p in f.people} == {"body25b"}
    assert all(len(f.people) >= 1 and not f.skipped for f in frames)
    main = max(frames[0].people, key=lambda p: p.box.height)
    # The main participant is a full body ~900 px tall in this portrait camera, with feet.
    assert 700 < main.box.height < 1100
    assert main.confidence[skeleton.JOINT_INDEX["left_heel"]] > 0.3
    assert detect_openpose_layout([np.asarray(_body25_person()).reshape(25, 3)]) == "body25"
