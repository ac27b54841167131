"""Occlusion at a shot change: a person hidden behind another in one view does not take the visible one's match."""

from __future__ import annotations

import numpy as np
import torch

from evaluation.humans.synthetic import look_at_camera as look_at, person_from_joints, random_bodies
from services.humans import reid
from services.humans.fit import multishot
from services.humans.fit.config import OcclusionConfig


def test_hidden_person_does_not_take_the_visible_ones_match(body):
    truth = random_bodies(body, 2, seed=7, spread=0.0)
    truth.transl[0] = torch.tensor([0.0, -0.6, 0.95])  # X, in front as camera a sees it
    truth.transl[1] = torch.tensor([0.35, 0.6, 0.95])  # Y, 1.2 m behind X, a little to the side
    joints = body(truth).joints.double().numpy()
    cam_a = look_at([0.0, -5.0, 1.5], [0.0, 0.0, 0.9])
    cam_b = look_at([5.0, 0.0, 1.5], [0.0, 0.0, 0.9])  # sees them side by side
    rng = np.random.default_rng(0)
    x_a = person_from_joints(cam_a, joints[0], noise_px=2.0, rng=rng)  # the visible person
    # Y's detection in view a: its face, and below it the keypoints of X's body (a detector's confusion)
    y_a = person_from_joints(cam_a, joints[1])
    xy = np.asarray(y_a.joints)
    xy[5:] = cam_a.project(joints[0])[5:]
    y_a = y_a.model_copy(update={"joints": xy.tolist()})
    people_a = [x_a, y_a]
    people_b = [person_from_joints(cam_b, j, noise_px=1.0, rng=rng) for j in joints]
    res = multishot.fit_shot_change(body, cam_a, people_a, cam_b, people_b)
    truth_pairs = {(0, 0), (1, 1)}
    assert res.cost[1, 0] < 0.05  # the plain cost makes the hidden person a good candidate for X's match
    cost = reid.occlusion_aware_cost(res, cam_a, people_a, cam_b, people_b, OcclusionConfig())
    assert np.isinf(cost[1, 0])  # Y's detection explains X's body, which X's own detection owns
    matched = {(m.i, m.j) for m in reid.match(cost, 0.1)}
    assert (0, 0) in matched and matched <= truth_pairs
    off = reid.occlusion_aware_cost(res, cam_a, people_a, cam_b, people_b, OcclusionConfig(enabled=False))
    assert np.array_equal(off, res.cost)


def _one_behind_another(body, seed: int, behind: list[float]):
    """Joints of X at the front and Y at `behind`, and two cameras: a (X in front of Y) and b (from the side)."""
    truth = random_bodies(body, 2, seed=seed, spread=0.0)
    truth.transl[0] = torch.tensor([0.0, -0.6, 0.95])
    truth.transl[1] = torch.tensor(behind)
    joints = body(truth).joints.double().numpy()
    return joints, look_at([0.0, -5.0, 1.5], [0.0, 0.0, 0.9]), look_at([5.0, 0.0, 1.5], [0.0, 0.0, 0.9])


def test_depth_order_leaves_out_joints_hidden_behind_a_nearer_person(body):
    joints, cam_a, cam_b = _one_behind_another(body, 7, [0.35, 0.6, 0.95])
    x_a = person_from_joints(cam_a, joints[0])
    y_a = person_from_joints(cam_a, joints[1])
    xy = np.asarray(y_a.joints)
    xy[7:] = cam_a.project(joints[0])[7:]  # Y's face and shoulders seen, the rest on X
    y_a = y_a.model_copy(update={"joints": xy.tolist()})
    people_a, people_b = [x_a, y_a], [person_from_joints(cam_b, j) for j in joints]
    res = multishot.fit_shot_change(body, cam_a, people_a, cam_b, people_b)
    cost = reid.occlusion_aware_cost(res, cam_a, people_a, cam_b, people_b, OcclusionConfig())
    assert cost[1, 1] < res.cost[1, 1] - 0.005  # Y's true pair, judged on the joints X does not hide
    assert cost[0, 0] == res.cost[0, 0]  # nothing hides X


def test_a_person_inside_a_nearer_persons_box_keeps_its_true_pair(body):
    # Y stands right behind X: in view a all of Y's detection lies inside X's box, though every keypoint is Y's
    joints, cam_a, cam_b = _one_behind_another(body, 2, [0.0, 1.2, 0.95])
    rng = np.random.default_rng(0)
    people_a = [person_from_joints(cam_a, j, noise_px=1.0, rng=rng) for j in joints]
    people_b = [person_from_joints(cam_b, j, noise_px=1.0, rng=rng) for j in joints]
    x, y = people_a[0].box, people_a[1].box
    assert x.x0 < y.x0 and y.x1 < x.x1 and x.y0 < y.y0 and y.y1 < x.y1
    res = multishot.fit_shot_change(body, cam_a, people_a, cam_b, people_b)
    cost = reid.occlusion_aware_cost(res, cam_a, people_a, cam_b, people_b, OcclusionConfig())
    assert cost[1, 1] <= res.cost[1, 1]  # leaving out the joints in X's box never makes Y's true pair dearer
    assert {(m.i, m.j) for m in reid.match(cost, 0.1)} == {(0, 0), (1, 1)}
