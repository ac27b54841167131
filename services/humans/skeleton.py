"""The one body skeleton every human stage speaks: COCO-17 plus six foot joints (23 joints).

This is the joint set anny's COCO keypoint regressor produces, in the same order, so fitted bodies
and 2D detections line up index for index:

====  ===============  ====  ================
  0   nose              12   right_hip
  1   left_eye          13   left_knee
  2   right_eye         14   right_knee
  3   left_ear          15   left_ankle
  4   right_ear         16   right_ankle
  5   left_shoulder     17   left_big_toe
  6   right_shoulder    18   right_big_toe
  7   left_elbow        19   left_small_toe
  8   right_elbow       20   right_small_toe
  9   left_wrist        21   left_heel
 10   right_wrist       22   right_heel
 11   left_hip
====  ===============  ====  ================

"left" is the person's left. Other keypoint layouts map onto it with an index table (source index
per skeleton joint, -1 where the source has no such joint: those joints get confidence 0).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from shared.contracts.keypoints import JOINT_NAMES, NUM_JOINTS  # the stored schema's joint order

JOINT_INDEX: Final[dict[str, int]] = {name: i for i, name in enumerate(JOINT_NAMES)}


def joints(*names: str) -> list[int]:
    """Indices of the named joints (raises KeyError on a typo)."""
    return [JOINT_INDEX[n] for n in names]


# Joint groups used by initialisation, metrics and priors.
TORSO: Final[tuple[int, ...]] = tuple(joints("left_shoulder", "right_shoulder", "left_hip", "right_hip"))
FACE: Final[tuple[int, ...]] = tuple(joints("nose", "left_eye", "right_eye", "left_ear", "right_ear"))
HIPS: Final[tuple[int, ...]] = tuple(joints("left_hip", "right_hip"))  # their midpoint: the pelvis
SHOULDERS: Final[tuple[int, ...]] = tuple(joints("left_shoulder", "right_shoulder"))
FEET: Final[tuple[int, ...]] = tuple(range(17, 23))
# Person-left / person-right swap, for flip tests and mirrored inputs.
FLIP: Final[tuple[int, ...]] = (0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15, 18, 17, 20, 19, 22, 21)
# Bones drawn in visualisations and used for limb-length checks: pairs of joint indices.
BONES: Final[tuple[tuple[int, int], ...]] = (
    (5, 7), (7, 9), (6, 8), (8, 10), (5, 6), (11, 12), (5, 11), (6, 12),
    (11, 13), (13, 15), (12, 14), (14, 16), (15, 17), (15, 19), (15, 21), (16, 18), (16, 20), (16, 22),
    (0, 1), (0, 2), (1, 3), (2, 4),
)


def _table(mapping: dict[str, int]) -> tuple[int, ...]:
    unknown = set(mapping) - set(JOINT_NAMES)
    if unknown:
        raise ValueError(f"unknown skeleton joints {sorted(unknown)}")
    return tuple(mapping.get(name, -1) for name in JOINT_NAMES)


# COCO-17 (also the first 17 of COCO-WholeBody): identical order.
FROM_COCO17: Final[tuple[int, ...]] = tuple(range(17)) + (-1,) * 6

# OpenPose BODY_25: 0 Nose 1 Neck 2 RShoulder 3 RElbow 4 RWrist 5 LShoulder 6 LElbow 7 LWrist 8 MidHip
# 9 RHip 10 RKnee 11 RAnkle 12 LHip 13 LKnee 14 LAnkle 15 REye 16 LEye 17 REar 18 LEar
# 19 LBigToe 20 LSmallToe 21 LHeel 22 RBigToe 23 RSmallToe 24 RHeel. Neck and MidHip are dropped.
FROM_BODY25: Final[tuple[int, ...]] = _table(
    {
        "nose": 0, "left_eye": 16, "right_eye": 15, "left_ear": 18, "right_ear": 17,
        "left_shoulder": 5, "right_shoulder": 2, "left_elbow": 6, "right_elbow": 3,
        "left_wrist": 7, "right_wrist": 4, "left_hip": 12, "right_hip": 9,
        "left_knee": 13, "right_knee": 10, "left_ankle": 14, "right_ankle": 11,
        "left_big_toe": 19, "right_big_toe": 22, "left_small_toe": 20, "right_small_toe": 23,
        "left_heel": 21, "right_heel": 24,
    }
)

# OpenPose BODY_25B (openpose_train experimental): COCO-17 order for 0-16, then 17 UpperNeck,
# 18 HeadTop, 19 LBigToe 20 LSmallToe 21 LHeel 22 RBigToe 23 RSmallToe 24 RHeel.
# UpperNeck and HeadTop are dropped.
FROM_BODY25B: Final[tuple[int, ...]] = tuple(range(17)) + (19, 22, 20, 23, 21, 24)

# OpenPose COCO-18: 0 Nose 1 Neck 2 RShoulder 3 RElbow 4 RWrist 5 LShoulder 6 LElbow 7 LWrist
# 8 RHip 9 RKnee 10 RAnkle 11 LHip 12 LKnee 13 LAnkle 14 REye 15 LEye 16 REar 17 LEar.
FROM_OPENPOSE_COCO18: Final[tuple[int, ...]] = _table(
    {
        "nose": 0, "left_eye": 15, "right_eye": 14, "left_ear": 17, "right_ear": 16,
        "left_shoulder": 5, "right_shoulder": 2, "left_elbow": 6, "right_elbow": 3,
        "left_wrist": 7, "right_wrist": 4, "left_hip": 11, "right_hip": 8,
        "left_knee": 12, "right_knee": 9, "left_ankle": 13, "right_ankle": 10,
    }
)

# COCO-WholeBody foot_kpts: left big toe, left small toe, left heel, right big toe, right small toe,
# right heel (indices into the 6-point foot array).
FROM_WHOLEBODY_FOOT: Final[tuple[int, ...]] = _table(
    {
        "left_big_toe": 0, "left_small_toe": 1, "left_heel": 2,
        "right_big_toe": 3, "right_small_toe": 4, "right_heel": 5,
    }
)

# MediaPipe BlazePose 33 landmarks: 0 nose, 2 left_eye, 5 right_eye, 7 left_ear, 8 right_ear,
# 11/12 shoulders, 13/14 elbows, 15/16 wrists, 23/24 hips, 25/26 knees, 27/28 ankles, 29/30 heels,
# 31/32 foot_index (tip of the foot, between the first two toes: taken as the big toe).
# BlazePose has no small toe.
FROM_BLAZEPOSE33: Final[tuple[int, ...]] = _table(
    {
        "nose": 0, "left_eye": 2, "right_eye": 5, "left_ear": 7, "right_ear": 8,
        "left_shoulder": 11, "right_shoulder": 12, "left_elbow": 13, "right_elbow": 14,
        "left_wrist": 15, "right_wrist": 16, "left_hip": 23, "right_hip": 24,
        "left_knee": 25, "right_knee": 26, "left_ankle": 27, "right_ankle": 28,
        "left_big_toe": 31, "right_big_toe": 32, "left_heel": 29, "right_heel": 30,
    }
)

SOURCE_TABLES: Final[dict[str, tuple[int, ...]]] = {
    "coco17": FROM_COCO17,
    "body25": FROM_BODY25,
    "body25b": FROM_BODY25B,
    "openpose_coco18": FROM_OPENPOSE_COCO18,
    "blazepose33": FROM_BLAZEPOSE33,
}
SOURCE_SIZES: Final[dict[str, int]] = {
    "coco17": 17, "body25": 25, "body25b": 25, "openpose_coco18": 18, "blazepose33": 33,
}


def remap(points: np.ndarray, confidence: np.ndarray, table: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Map source keypoints [S,2] and confidences [S] to the skeleton: ([23,2], [23]).

    Joints the source lacks get position 0 and confidence 0.
    """
    idx = np.asarray(table, dtype=int)
    if idx.shape != (NUM_JOINTS,):
        raise ValueError(f"a mapping table has {NUM_JOINTS} entries, got {idx.shape}")
    have = idx >= 0
    out_xy = np.zeros((NUM_JOINTS, 2), dtype=np.float64)
    out_c = np.zeros(NUM_JOINTS, dtype=np.float64)
    out_xy[have] = points[idx[have], :2]
    out_c[have] = confidence[idx[have]]
    return out_xy, out_c


def to_body25(points: np.ndarray, confidence: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Skeleton keypoints [23,2] and confidences [23] in OpenPose BODY_25 order: ([25,2], [25]).

    Neck and MidHip, which the skeleton lacks, are the midpoints of the shoulders and of the hips
    (confidence: the smaller of the two; 0 when either is unseen).
    """
    xy = np.zeros((25, 2), dtype=np.float64)
    conf = np.zeros(25, dtype=np.float64)
    for j, src in enumerate(FROM_BODY25):
        if src >= 0:
            xy[src], conf[src] = points[j], confidence[j]
    for target, (a, b) in ((1, (5, 6)), (8, (11, 12))):
        c = min(confidence[a], confidence[b])
        if c > 0:
            xy[target], conf[target] = 0.5 * (points[a] + points[b]), c
    return xy, conf
