"""Within-shot tracking, identities across shot changes, and the metrics."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.humans import metrics
from services.humans import reid
from services.humans.config import TrackerConfig
from shared.contracts.boxes import Box
from shared.contracts.keypoints import PersonKeypoints


def _person(x: float, y: float = 0.0) -> PersonKeypoints:
    xy = np.stack([np.linspace(0, 40, 23) + x, np.linspace(0, 200, 23) + y], 1)
    return PersonKeypoints(joints=xy.tolist(), confidence=[1.0] * 23, box=Box(x0=x, y0=y, x1=x + 40, y1=y + 200), score=1.0)


def test_track_shot_follows_people_and_survives_gaps():
    frames = [
        [_person(0), _person(300)],
        [_person(305), _person(4)],  # order swapped, small motion
        [_person(8)],  # the second person is missed once
        [_person(310), _person(12)],
        [_person(900)],  # somebody new
    ]
    ids = reid.track_shot(frames)
    assert ids[0] == [0, 1] and ids[1] == [1, 0] and ids[2] == [0] and ids[3] == [1, 0] and ids[4] == [2]


def test_assign_identities_across_shots():
    tracks = {"s1": {0, 1}, "s2": {0, 1}, "s3": {0}}
    links = [
        reid.ShotChangeLink("s1", "s2", ((0, 1), (1, 0))),
        reid.ShotChangeLink("s2", "s3", ((1, 0),)),
        reid.ShotChangeLink("s1", "s2", ((0, 0),)),  # contradicts: s1/0 is already s2/1
    ]
    ids = reid.assign_identities(tracks, links)
    assert ids[("s1", 0)] == ids[("s2", 1)] == ids[("s3", 0)]
    assert ids[("s1", 1)] == ids[("s2", 0)]
    assert ids[("s1", 0)] != ids[("s1", 1)]
    assert len(set(ids.values())) == 2


def test_3d_metrics():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(4, 23, 3))
    assert np.allclose(metrics.mpjpe(gt, gt), 0)
    theta = 0.7
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0], [0, 0, 1]])
    moved = 1.3 * gt @ R.T + np.array([1.0, 2.0, 3.0])
    assert np.all(metrics.mpjpe(moved, gt) > 0.5)
    assert np.allclose(metrics.pa_mpjpe(moved, gt), 0, atol=1e-9)
    mask = np.ones((4, 23), bool)
    mask[:, 0] = False
    gt_nan = gt.copy()
    gt_nan[:, 0] = np.nan
    assert np.allclose(metrics.mpjpe(gt + 0.1 * np.array([1.0, 0, 0]), gt_nan, mask), 0.1)
    assert np.allclose(metrics.pa_mpjpe(moved, gt_nan, mask), 0, atol=1e-9)


def test_pck_and_prf():
    gt = _person(0).xy()
    torso = metrics.torso_size(gt)
    pred = gt.copy()
    pred[:5] += 0.6 * torso  # five joints off by more than half the torso
    acc, n = metrics.pck(pred, gt, np.ones(23), alpha=0.5)
    assert n == 23 and acc == pytest.approx(18 / 23)
    prf = metrics.reid_prf([(0, 1), (1, 0), (2, 2)], [(0, 1), (1, 0), (3, 3)])
    assert prf.precision == pytest.approx(2 / 3) and prf.recall == pytest.approx(2 / 3) and prf.true_positives == 2
    assert metrics.reid_prf([], []).f1 == 1.0


def test_match_counts_the_no_match_option():
    from services.humans import reid

    # A plain assignment thresholded afterwards picks (0,1)+(1,0) (sum 0.21 < 0.22); with leaving a
    # detection unmatched priced at threshold/2 per side, (0,0) alone is optimal.
    cost = np.array([[0.02, 0.15], [0.06, 0.20]])
    assert [(m.i, m.j) for m in reid.match(cost, 0.15)] == [(0, 0)]
    assert sorted((m.i, m.j) for m in reid.match(cost, 0.5)) == [(0, 1), (1, 0)]
    assert sorted((m.i, m.j) for m in reid.match(np.array([[0.01, 0.9], [0.9, 0.02], [0.5, 0.5]]), 0.1)) == [(0, 0), (1, 1)]


def test_track_shot_with_velocity_follows_a_person_walking_fast():
    # steps of 20 then 30 px a frame: the last box is too far for IoU and keypoints alone, not once moved forward
    frames = [[_person(x), _person(600)] for x in (0, 20, 50, 80, 110)]
    assert len({ids[0] for ids in reid.track_shot(frames)}) > 1
    ids = reid.track_shot(frames, TrackerConfig(velocity=0.5))
    assert {i[0] for i in ids} == {0} and {i[1] for i in ids} == {1}
