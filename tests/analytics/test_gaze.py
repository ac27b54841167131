"""Gaze on posed anny actors with known answers: the ray is the head's forward axis, a body posed to look at
another hits that body, a wall in between is the set, and across a cut the ray lands on the person it looked at."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.analytics.config import GazeConfig
from services.analytics.gaze.episode import episode_gaze, looks_at_table
from services.analytics.gaze.head_pose import gaze_rays
from services.analytics.inputs import frame_camera
from services.humans.cameras import Camera
from shared.geometry.density_grid import DensityGrid
from shared.synthetic.sitcom.cast import BONE
from tests.analytics.scenes import camera_frame, fit_of, humans_file, standing


def test_the_head_rotation_is_the_full_chain_s_head_bone(body):
    rng = np.random.default_rng(0)
    pose = torch.as_tensor(rng.normal(0, 0.3, (5, body.num_pose, 3)), dtype=body.dtype)
    shape = torch.as_tensor(rng.uniform(0.2, 0.8, (5, body.num_shape)), dtype=body.dtype)
    state = body.shape_state(shape)
    head = list(body.reference_anny().bone_labels).index("head")
    full = body.bone_transforms(state, pose)[:, head, :3, :3]
    assert torch.allclose(body.bone_rotation(state, pose, "head"), full, atol=1e-5)


def test_the_gaze_ray_is_the_posed_head_s_forward_axis(cast, actors, body):
    cam = camera_frame("f0", [0.0, -4.0, 1.6], [0.0, 0.0, 1.2])
    looker = standing(cast, actors[0], 0.0, 0.0, np.array([2.0, 1.0, 1.9]))
    origins, directions, conf, sources, _ = gaze_rays(body, [fit_of(looker, 0, cam)], [Camera.from_frame(cam)],
                                                   GazeConfig(face_pnp=False))
    angle = np.degrees(np.arccos(np.clip(directions[0] @ looker.gaze, -1, 1)))
    assert angle < 0.5 and sources == ["body_head"]
    assert np.allclose(origins[0], looker.head, atol=1e-6) and conf[0] == 0.0  # its face is turned from the camera


def test_the_face_keypoints_turn_a_head_the_fit_left_straight(cast, actors, body):
    cam = camera_frame("f0", [0.5, -3.0, 1.6], [0.0, 0.0, 1.5], focal=600.0)
    looker = standing(cast, actors[0], 0.0, 0.0, np.array([-2.0, -2.0, 1.9]), yaw=0.0)  # head turned ~45 deg
    fit = fit_of(looker, 0, cam)
    pose = np.asarray(fit.params.pose)
    pose[[BONE["neck01"], BONE["head"]]] = 0.0  # the fit missed the head's turn; the keypoints saw it
    fit = fit.model_copy(update={"params": fit.params.model_copy(update={"pose": pose.tolist()})})
    camera = Camera.from_frame(cam)

    def error(conf: GazeConfig) -> tuple[float, str]:
        _, d, _, src, _ = gaze_rays(body, [fit], [camera], conf)
        return float(np.degrees(np.arccos(np.clip(d[0] @ looker.gaze, -1, 1)))), src[0]

    body_only, face_only, fused = (error(GazeConfig(face_pnp=False)), error(GazeConfig()),
                                   error(GazeConfig(face_weight=0.5)))
    assert body_only[0] > 30 and face_only == (pytest.approx(0.0, abs=3.0), "face_pnp")
    assert fused[1] == "fused" and fused[0] < body_only[0] / 2 + 3


@pytest.fixture(scope="module")
def trio(cast, actors):
    """Actor 0 looks at actor 1; actor 2 stands off to the side, looking at the floor in front of the camera."""
    a = standing(cast, actors[0], -1.0, 0.0, None, yaw=0.0)
    b = standing(cast, actors[1], 1.0, 0.2, a.head)
    looker = standing(cast, actors[0], -1.0, 0.0, b.head)
    side = standing(cast, actors[2], 0.0, 2.0, np.array([0.0, -3.0, 0.0]))
    return looker, b, side


def test_a_body_posed_to_look_at_another_hits_that_body(trio, body):
    looker, target, side = trio
    cam = camera_frame("f0", [0.0, -5.0, 1.5], [0.0, 0.5, 1.2])
    h = humans_file([(cam, [fit_of(looker, 0, cam, 0), fit_of(target, 1, cam, 1), fit_of(side, 2, cam, 2)])])
    gaze = episode_gaze(h, [frame_camera(cam, f) for f in h.frames], body, None, GazeConfig(), "m", 1.0)
    people = {p.track_id: p for p in gaze.frames[0].people}
    assert people[0].target.kind == "person" and people[0].target.track_id == 1
    assert people[0].target.part == "head"
    assert people[0].target.distance == pytest.approx(np.linalg.norm(target.head - looker.head), rel=0.05)
    assert people[2].target.kind == "none"  # looks at the floor, and there is no set to meet
    rows = looks_at_table(gaze, 0.5)
    assert any(r.track_id == 0 and r.target_track_id == 1 and r.seconds == 0.5 for r in rows)


def test_a_wall_between_them_makes_the_target_the_set(trio, body):
    looker, target, _ = trio
    cam = camera_frame("f0", [0.0, -5.0, 1.5], [0.0, 0.5, 1.2])
    grid = DensityGrid.from_box(np.array([-3.0, -3.0, 0.0]), np.array([3.0, 3.0, 3.0]), 0.1)
    sigma = grid.sigma.copy()
    xs = grid.index_to_world(np.stack([np.arange(sigma.shape[0]), np.zeros(sigma.shape[0]),
                                       np.zeros(sigma.shape[0])], 1))[:, 0]
    sigma[np.abs(xs) < 0.1] = 50.0  # a wall across x = 0, between them
    grid = DensityGrid.create(sigma, grid.world_to_grid)
    h = humans_file([(cam, [fit_of(looker, 0, cam, 0), fit_of(target, 1, cam, 1)])])
    gaze = episode_gaze(h, [frame_camera(cam, f) for f in h.frames], body, grid, GazeConfig(), "m", 1.0)
    t = gaze.frames[0].people[0].target
    assert t.kind == "set" and abs(t.point[0]) < 0.2


def test_across_a_cut_the_ray_lands_on_the_person_it_looked_at(trio, body):
    looker, target, side = trio
    wide = camera_frame("a", [0.0, -5.0, 1.5], [0.0, 0.5, 1.2], shot="s0", time_s=0.0)
    # the reverse shot: over the looker's shoulder onto the person looked at
    reverse = camera_frame("b", [-2.0, -0.3, 1.6], target.head, focal=400.0, shot="s1", time_s=0.5)
    h = humans_file([(wide, [fit_of(looker, 0, wide, 0), fit_of(side, 2, wide, 1)]),
                     (reverse, [fit_of(target, 1, reverse, 0), fit_of(side, 2, reverse, 1)])])
    gaze = episode_gaze(h, [frame_camera(c, f) for c, f in zip((wide, reverse), h.frames)], body, None,
                        GazeConfig(), "m", 1.0)
    cut = {c.track_id: c for c in gaze.shot_changes}
    assert cut[0].frame_a == "a" and cut[0].frame_b == "b" and cut[0].lands_on_track == 1
    assert cut[0].in_image_b
    u, v = cut[0].pixel_b
    assert abs(u - 160) < 20 and abs(v - 90) < 20  # the reverse shot is aimed at the target's head


def test_a_head_facing_away_from_a_camera_that_sees_its_face_is_mirrored_towards_it(cast, actors, body):
    cam = camera_frame("f0", [0.0, -4.0, 1.6], [0.0, 0.0, 1.2])
    looker = standing(cast, actors[0], 0.0, 0.0, np.array([2.0, 1.0, 1.9]))  # faces away from the camera
    fit = fit_of(looker, 0, cam)
    kp = np.asarray(fit.keypoints)
    kp[:, 2] = 1.0  # yet the detector reports the front of the face: the fit's front/back is the wrong one
    fit = fit.model_copy(update={"keypoints": kp.tolist()})
    camera = Camera.from_frame(cam)
    d = gaze_rays(body, [fit], [camera], GazeConfig(face_pnp=False)).directions
    ray = (looker.head - camera.center) / np.linalg.norm(looker.head - camera.center)
    mirrored = looker.gaze - 2 * (looker.gaze @ ray) * ray
    assert d[0] @ ray < 0 and np.degrees(np.arccos(np.clip(d[0] @ mirrored, -1, 1))) < 0.5


def _facing_away(cast, actors):
    """A camera behind actor 0, who looks at actor 1 standing beyond them; the fit took the head to face the camera
    (the mirror image: the same picture), and BlazePose reports the front of the face at full confidence."""
    cam = camera_frame("f0", [0.0, -4.0, 1.6], [0.0, 0.0, 1.4])
    camera = Camera.from_frame(cam)
    target = standing(cast, actors[1], 0.6, 2.5, None, yaw=np.pi)
    looker = standing(cast, actors[0], 0.0, 0.0, target.head)
    ray = (looker.head - camera.center) / np.linalg.norm(looker.head - camera.center)
    mirrored = looker.gaze - 2 * (looker.gaze @ ray) * ray
    fitted = standing(cast, actors[0], 0.0, 0.0, looker.head + 2.0 * mirrored, yaw=0.0)
    fit = fit_of(fitted, 0, cam)
    kp = np.asarray(fit.keypoints)
    kp[:, 2] = 1.0
    return cam, camera, looker, target, fit.model_copy(update={"keypoints": kp.tolist()}), ray


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_a_head_seen_from_behind_where_no_face_is_found_gazes_away_from_the_camera(cast, actors, body):
    _, camera, looker, _, fit, ray = _facing_away(cast, actors)
    conf = GazeConfig(face_pnp=False)
    by_keypoints = gaze_rays(body, [fit], [camera], conf)  # the front of the face "seen": towards the camera
    assert by_keypoints.directions[0] @ ray < 0 and by_keypoints.face[0] == 1
    no_face = fit.model_copy(update={"face_score": 0.0})  # the humans stage found no face in the head's window
    rays = gaze_rays(body, [no_face], [camera], conf)
    assert rays.face[0] == -1 and rays.directions[0] @ ray > 0
    assert _angle(rays.directions[0], looker.gaze) < 5.0
    unused = gaze_rays(body, [no_face], [camera], GazeConfig(face_pnp=False, face_detector=False))
    assert unused.face[0] == 1 and unused.directions[0] @ ray < 0  # the score not read: the keypoints decide
    found = gaze_rays(body, [fit.model_copy(update={"face_score": 0.9})], [camera], conf)  # as the keypoints say
    assert found.face[0] == 1 and found.directions[0] @ ray < 0
    # the ray's confidence is the face score where there is one (the keypoints' 1.0 says nothing of front or back)
    assert rays.confidence[0] == 0.0 and found.confidence[0] == 0.9 and unused.confidence[0] == 1.0


def test_a_looker_whose_face_is_not_seen_still_gets_its_target(cast, actors, body):
    cam, _, _, target, fit, _ = _facing_away(cast, actors)
    scored = [fit.model_copy(update={"face_score": 0.0}),
              fit_of(target, 1, cam, 1).model_copy(update={"face_score": 0.9})]
    h = humans_file([(cam, scored)])
    cameras = [frame_camera(cam, f) for f in h.frames]
    gaze = episode_gaze(h, cameras, body, None, GazeConfig(), "m", 1.0)
    looker = gaze.frames[0].people[0]
    assert looker.target.kind == "person" and looker.target.track_id == 1 and not looker.face_towards_camera
    unscored = humans_file([(cam, [fit, fit_of(target, 1, cam, 1)])])  # a humans.json older than the face score
    by_keypoints = episode_gaze(unscored, cameras, body, None, GazeConfig(), "m", 1.0)
    assert by_keypoints.frames[0].people[0].target.kind != "person"


def test_the_head_nearest_the_ray_in_angle_is_the_target_not_the_first_along_it(trio, body):
    looker, target, side = trio
    cam = camera_frame("f0", [0.0, -5.0, 1.5], [0.0, 0.5, 1.2])
    # someone just short of the target, 20 deg off the ray: nearer along it, farther in angle
    d = (target.head - looker.head) / np.linalg.norm(target.head - looker.head)
    near = looker.head + 0.8 * np.linalg.norm(target.head - looker.head) * (
        np.cos(np.radians(20)) * d + np.sin(np.radians(20)) * np.array([0.0, -1.0, 0.0]))
    bystander = fit_of(side, 2, cam, 2)
    shift = near - side.head
    bystander = bystander.model_copy(update={"joints_world": (np.asarray(bystander.joints_world) + shift).tolist()})
    h = humans_file([(cam, [fit_of(looker, 0, cam, 0), fit_of(target, 1, cam, 1), bystander])])
    gaze = episode_gaze(h, [frame_camera(cam, f) for f in h.frames], body, None, GazeConfig(), "m", 1.0)
    assert gaze.frames[0].people[0].target.track_id == 1
