"""Multi-shot fitting recovers known bodies; Hungarian re-ID recovers a known permutation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evaluation.humans import metrics
from evaluation.humans.synthetic import look_at_camera as look_at
from evaluation.humans.synthetic import person_from_joints, random_bodies
from services.humans import reid, skeleton
from services.humans.fit import multishot
from services.humans.keypoints.io import confident


@pytest.fixture(scope="module")
def scene(body):
    """Three people side by side, seen by two calibrated cameras (the two sides of a shot change)."""
    truth = random_bodies(body, 3, seed=3)
    joints = body(truth).joints.double().numpy()
    cam_a = look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9])
    cam_b = look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9])
    perm = [2, 0, 1]  # detection k of shot b is person perm[k]
    people_a = [person_from_joints(cam_a, j) for j in joints]
    people_b = [person_from_joints(cam_b, joints[p]) for p in perm]
    return {"truth": truth, "joints": joints, "cam_a": cam_a, "cam_b": cam_b, "perm": perm, "people_a": people_a,
            "people_b": people_b}


def _expected(perm):
    return {(p, k) for k, p in enumerate(perm)}


def test_calibrated_recovers_bodies_and_identities(body, scene):
    res = multishot.fit_shot_change(body, scene["cam_a"], scene["people_a"], scene["cam_b"], scene["people_b"])
    assert res.cost.shape == (3, 3)
    matches = reid.match(res.cost, threshold=0.05)
    assert {(m.i, m.j) for m in matches} == _expected(scene["perm"])
    for m in matches:
        pair = res.pair(m.i, m.j)
        truth = scene["joints"][m.i]
        assert metrics.mpjpe(pair.joints_a, truth) < 0.02  # metres
        assert metrics.mpjpe(pair.joints_b, truth) < 0.02
        assert max(pair.reproj_px) < 2.0
        assert abs(pair.height_m - float(body(scene["truth"].index([m.i])).height)) < 0.03
    wrong = [res.cost[i, j] for i in range(3) for j in range(3) if (i, j) not in _expected(scene["perm"])]
    assert min(wrong) > 5 * max(m.cost for m in matches)


def test_partial_and_uncalibrated_recover_identities(body, scene):
    for mode in ("partial", "uncalibrated"):
        res = multishot.fit_shot_change(
            body, scene["cam_a"], scene["people_a"], scene["cam_b"], scene["people_b"], multishot.MultiShotConfig(mode=mode)
        )
        assert {(m.i, m.j) for m in reid.match(res.cost, threshold=0.2)} == _expected(scene["perm"]), mode
        pair = res.pair(0, 1)
        assert pair.frame == "camera"
        # Up to a similarity (unknown extrinsics / focal), the body is right.
        assert metrics.pa_mpjpe(pair.joints_a, scene["joints"][0]) < (0.02 if mode == "partial" else 0.08)


def test_triangulation_baseline_and_threshold(scene):
    cost = reid.triangulation_cost(scene["cam_a"], scene["people_a"], scene["cam_b"], scene["people_b"])
    assert {(m.i, m.j) for m in reid.match(cost, threshold=0.01)} == _expected(scene["perm"])
    # A threshold below every cost leaves everyone unmatched; inf never matches.
    assert reid.match(cost + 1.0, threshold=0.5) == []
    inf = np.full((2, 2), np.inf)
    inf[0, 1] = 0.1
    assert [(m.i, m.j) for m in reid.match(inf, threshold=1.0)] == [(0, 1)]


def test_sparse_and_empty_detections(body, scene):
    truth = scene["joints"][0]

    def legs_only(n: int):
        conf = np.zeros(23)
        conf[[13, 14, 15, 16][:n]] = 1.0
        sparse = person_from_joints(scene["cam_b"], truth, conf)
        return multishot.fit_shot_change(body, scene["cam_a"], scene["people_a"][:1], scene["cam_b"], [sparse])

    # Four leg joints seen in both views (min_common_joints): a small finite cost, the fit still the person.
    four = legs_only(4)
    assert four.cost.shape == (1, 1) and 0.0 <= four.cost[0, 0] < 0.02
    assert float(metrics.mpjpe(four.pair(0, 0).joints_a, truth)) < 0.10
    # Three: too few joints in common to judge the pair: inf, never matched.
    three = legs_only(3)
    assert np.isinf(three.cost[0, 0]) and reid.match(three.cost, 1.0) == []
    empty = multishot.fit_shot_change(body, scene["cam_a"], [], scene["cam_b"], scene["people_b"])
    assert empty.cost.shape == (0, 3) and reid.match(empty.cost, 1.0) == []


def test_weighted_similarity_ignores_zero_weight_points():
    """The one Umeyama (shared.geometry.similarity) with the weights the fitter's initialisation gives it."""
    from shared.geometry.similarity import umeyama

    rng = np.random.default_rng(1)
    src = rng.normal(size=(12, 3))
    angle = 0.7
    rot = np.array([[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    dst = 1.8 * src @ rot.T + np.array([0.5, -1.0, 2.0])
    dst[:3] += rng.normal(scale=5.0, size=(3, 3))  # three wild points
    weights = np.r_[np.zeros(3), np.ones(9)]
    sim = umeyama(src, dst, weights)
    assert sim.scale == pytest.approx(1.8) and np.allclose(sim.rotation, rot) and np.allclose(sim.apply(src[3:]), dst[3:])
    assert not np.isclose(umeyama(src, dst).scale, 1.8, atol=1e-3)  # unweighted, the outliers pull it off
    uniform = umeyama(src, dst, np.full(12, 3.0))
    assert np.allclose(uniform.matrix(), umeyama(src, dst).matrix())


@pytest.fixture(scope="module")
def seated(body):
    """A tall person seated (thighs forward, knees bent: the generated episode's sofa pose) seen from the front and
    from 40 degrees aside; the legs' keypoints at their true pixels but with BlazePose's low confidence for legs
    it barely sees (0.1), the upper body confident. The legs are not the seated start pose (thighs and knees at
    1.5 rad): the thighs 1.2 and 1.0 rad forward, one turned out, the knees bent 1.1 and 1.8 rad."""
    truth = body.zero_params(1)
    truth.shape = body.shape_for_height(torch.tensor([1.9])).reshape(1, -1)
    pose = torch.zeros(1, body.num_pose, 3)
    for side, thigh, knee in (("L", [-1.2, 0.0, 0.2], 1.1), ("R", [-1.0, 0.0, 0.0], 1.8)):
        pose[0, body.pose_names.index(f"upperleg01.{side}")] = torch.tensor(thigh)
        pose[0, body.pose_names.index(f"lowerleg01.{side}")] = torch.tensor([knee, 0.0, 0.0])
    truth.pose = pose
    truth.transl = torch.tensor([[0.0, 0.0, 0.55]])
    joints = body(truth).joints[0].double().numpy()
    conf = np.where(np.arange(len(joints)) >= skeleton.JOINT_INDEX["left_knee"], 0.1, 1.0)
    cam_a = look_at([0.3, -3.5, 1.2], [0.0, 0.0, 0.7])
    cam_b = look_at([2.6, -2.6, 1.4], [0.0, 0.0, 0.7])
    return joints, cam_a, person_from_joints(cam_a, joints, conf), cam_b, person_from_joints(cam_b, joints, conf)


@pytest.mark.parametrize("hypothesis", [True, False])
def test_seated_person_with_unsure_legs_is_fitted_seated(body, seated, hypothesis):
    joints, cam_a, a, cam_b, b = seated
    cfg = multishot.MultiShotConfig(seated_hypothesis=hypothesis)
    pair = multishot.fit_shot_change(body, cam_a, [a], cam_b, [b], cfg).pair(0, 0)
    legs = list(range(skeleton.JOINT_INDEX["left_knee"], skeleton.NUM_JOINTS))
    knees = skeleton.joints("left_knee", "right_knee")
    leg_error = np.linalg.norm(pair.joints_a[legs] - joints[legs], axis=-1).mean()
    if not hypothesis:  # the rest pose's straight legs win: the fit this change mends (kept as the control)
        assert leg_error > 0.15
        return
    assert pair.seated
    assert leg_error < 0.08  # metres
    assert np.abs(pair.joints_a[knees, 2] - joints[knees, 2]).max() < 0.08  # knees at the seat's height, not below
    assert abs(pair.height_m - 1.9) < 0.06
    # The fit left the start pose for the true legs: its knee bends are the truth's, not the start's 1.5 rad.
    bends = [float(pair.params_a.pose[0, h.pose_index] @ torch.tensor(h.axis, dtype=pair.params_a.pose.dtype))
             for h in body.hinges if h.name.endswith("knee")]
    assert bends == pytest.approx([1.1, 1.8], abs=0.2)


def test_calibrated_fit_keeps_the_body_out_of_the_set(body):
    """A standing person on a solid floor (a density grid solid below z = 0) whose ankles and feet the detector puts
    12 cm too low in both views, with low confidence (as BlazePose guesses feet it barely sees): without E_structure
    the fitted feet sink into the floor by most of it; with it (the default weight) they sink less and the body is
    nearer the truth."""
    from services.humans.fit.structure import StructureTerm
    from shared.geometry.density_grid import DensityGrid

    grid = DensityGrid.from_box(np.array([-3.0, -3.0, -0.5]), np.array([3.0, 3.0, 2.5]), 0.05)
    z = grid.voxel_centers_world()[:, 2].reshape(grid.sigma.shape)
    floor = StructureTerm(DensityGrid.create(np.where(z < 0.0, 200.0, 0.0).astype(np.float32), grid.world_to_grid))
    truth = body.zero_params(1)
    truth.shape = body.shape_for_height(torch.tensor([1.75])).reshape(1, -1)
    rest = body(truth, vertices="full")
    truth.transl = torch.tensor([[0.0, 0.0, -float(rest.vertices[0, :, 2].min())]])  # soles on z = 0
    joints = body(truth).joints[0].double().numpy()
    low = list(range(skeleton.JOINT_INDEX["left_ankle"], skeleton.NUM_JOINTS))
    shown = joints.copy()
    shown[low, 2] -= 0.12
    conf = np.where(np.isin(np.arange(len(joints)), low), 0.3, 1.0)
    cam_a = look_at([0.5, -4.0, 1.3], [0.0, 0.0, 0.9])
    cam_b = look_at([3.5, -2.5, 1.5], [0.0, 0.0, 0.9])
    a, b = person_from_joints(cam_a, shown, conf), person_from_joints(cam_b, shown, conf)
    fits = {}
    for use in (False, True):  # the multi-shot fit's own switch (MultiShotConfig.use_structure)
        cfg = multishot.MultiShotConfig(use_structure=use, seated_hypothesis=False)
        fits[use] = multishot.fit_shot_change(body, cam_a, [a], cam_b, [b], cfg, structure=floor).pair(0, 0)
    sink = {w: float(joints[low, 2].mean() - f.joints_a[low, 2].mean()) for w, f in fits.items()}
    error = {w: float(metrics.mpjpe(f.joints_a, joints)) for w, f in fits.items()}
    off, on = False, True
    assert sink[off] > 0.07  # metres: the control follows the feet into the floor
    assert sink[on] < sink[off] - 0.015
    assert error[on] < error[off] - 0.003


def test_the_stage_loads_e_structure_for_either_fit_that_uses_it():
    """Review finding 7: `monocular.use_structure` no longer switches the multi-shot fits' E_structure off; each fit
    has its own switch, and the grid is loaded where either uses it."""
    from services.humans import inputs
    from services.humans.config import HumansStageConfig
    from shared.geometry.density_grid import DensityGrid
    from shared.stage_context import SilentContext

    grid = inputs.SetGrid(DensityGrid.from_box(np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 1.0]), 0.1))
    for mono, multi, loaded in ((True, True, True), (False, True, True), (True, False, True), (False, False, False)):
        conf = HumansStageConfig.model_validate({"monocular": {"use_structure": mono}, "multishot": {"use_structure": multi}})
        assert (inputs.load_structure(conf, grid, SilentContext()) is not None) is loaded, (mono, multi)


def test_seated_hips_move_away_from_the_shoulders_by_the_layouts_share_of_the_torso():
    """BlazePose puts a seated person's hips at the thigh's crease, 0.13 of the 2D torso above the body model's hip
    joints: the seated fit lowers them by that share where the whole torso is seen, per detection (layout)."""
    kp = np.zeros((2, skeleton.NUM_JOINTS, 2))
    kp[:, list(skeleton.SHOULDERS)] = [[90.0, 100.0], [110.0, 100.0]]
    kp[:, list(skeleton.HIPS)] = [[92.0, 200.0], [108.0, 200.0]]
    cf = np.ones((2, skeleton.NUM_JOINTS))
    cf[1, skeleton.SHOULDERS[0]] = 0.0  # a shoulder not seen: no torso to measure by
    out = multishot.seated_hips(kp, cf, np.array([0.13, 0.13]))
    assert np.allclose(out[0, list(skeleton.HIPS)], [[92.0, 213.0], [108.0, 213.0]])
    assert np.allclose(out[1], kp[1]) and np.allclose(np.delete(out[0], list(skeleton.HIPS), 0), np.delete(kp[0], list(skeleton.HIPS), 0))
    assert multishot.MultiShotConfig().seated_hip_shift == {}  # opt-in
    with pytest.raises(ValueError, match="unknown keypoint layouts"):
        multishot.MultiShotConfig(seated_hip_shift={"blazepose": 0.13})  # a misspelt layout would do nothing
    assert np.allclose(multishot.seated_hips(kp, cf, np.zeros(2)), kp)  # other layouts: as detected


def _guessed_feet_pair(body):
    """A body seen by two cameras whose feet the detector guessed halfway up to the knees at confidence 0.15: (the
    feet's joint indices, the guessed 3D joints, their confidences, camera a, camera b)."""
    truth = random_bodies(body, 1, seed=3)
    joints = body(truth).joints[0].double().numpy()
    feet = list(range(skeleton.JOINT_INDEX["left_ankle"], skeleton.NUM_JOINTS))
    guess = joints.copy()
    for side in ("left", "right"):  # guessed halfway up to the knee
        ks = [k for k in feet if skeleton.JOINT_NAMES[k].startswith(side)]
        guess[ks] = 0.5 * (joints[ks] + joints[skeleton.JOINT_INDEX[f"{side}_knee"]])
    conf = np.ones(len(joints))
    conf[feet] = 0.15
    cam_a = look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9])
    cam_b = look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9])
    return feet, guess, conf, cam_a, cam_b


def test_joints_under_the_layouts_min_confidence_are_no_evidence(body):
    """BlazePose reports feet it cannot see as guesses at a low confidence: under the layout's min_joint_confidence
    they are left out of the pair fit (the fit is the one without them), a confident joint and other layouts not."""
    feet, guess, conf, cam_a, cam_b = _guessed_feet_pair(body)

    views = [person_from_joints(cam, guess, conf).model_copy(update={"source": "blazepose33"}) for cam in (cam_a, cam_b)]
    unseen = [p.model_copy(update={"confidence": np.where(conf < 0.3, 0.0, conf).tolist(),
                                   "joints": np.where(conf[:, None] < 0.3, 0.0, p.xy()).tolist()}) for p in views]

    def height(people, cfg):
        return multishot.fit_shot_change(body, cam_a, people[:1], cam_b, people[1:], cfg).pair(0, 0).height_m

    cfg = multishot.MultiShotConfig(min_joint_confidence={"blazepose33": 0.3})
    without = height(unseen, multishot.MultiShotConfig())
    assert height(views, cfg) == pytest.approx(without, abs=1e-6)
    other = [p.model_copy(update={"source": "body25"}) for p in views]
    assert abs(height(other, cfg) - without) > 0.005  # another layout's low-confidence joints are kept
    assert multishot.MultiShotConfig().min_joint_confidence == {}
    with pytest.raises(ValueError, match="unknown keypoint layouts"):
        multishot.MultiShotConfig(min_joint_confidence={"blazepose": 0.3})


def test_feet_under_the_layouts_min_foot_confidence_are_no_evidence_a_knee_is(body):
    """min_foot_confidence leaves the layout's guessed ankles and feet out of the pair fit (the fit is the one without
    them) and keeps a low-confidence knee, which min_joint_confidence at the same value drops."""
    feet, guess, conf, cam_a, cam_b = _guessed_feet_pair(body)
    conf[skeleton.JOINT_INDEX["left_knee"]] = 0.15
    views = [person_from_joints(cam, guess, conf).model_copy(update={"source": "blazepose33"}) for cam in (cam_a, cam_b)]
    kept = multishot.feet_confident(views[0], 0.3)
    assert list(np.flatnonzero(kept.conf() == 0)) == feet and np.all(kept.xy()[feet] == 0)
    assert multishot.feet_confident(views[0], 0.0) is views[0]
    unseen = [multishot.feet_confident(p, 0.3) for p in views]

    def height(people, cfg):
        return multishot.fit_shot_change(body, cam_a, people[:1], cam_b, people[1:], cfg).pair(0, 0).height_m

    without = height(unseen, multishot.MultiShotConfig())
    assert height(views, multishot.MultiShotConfig(min_foot_confidence={"blazepose33": 0.3})) == pytest.approx(without, abs=1e-6)
    assert abs(height(views, multishot.MultiShotConfig(min_joint_confidence={"blazepose33": 0.3})) - without) > 1e-4
    assert multishot.MultiShotConfig().min_foot_confidence == {}
    with pytest.raises(ValueError, match="unknown keypoint layouts"):
        multishot.MultiShotConfig(min_foot_confidence={"blazepose": 0.3})


def test_shape_from_the_confident_joints_pose_from_all(body):
    """With the layout's shape_min_joint_confidence the pair fit's shape (its height) is the one fitted without the
    guessed feet, and its pose then fits them: the fitted feet lie nearer the guesses than in the fit without them."""
    feet, guess, conf, cam_a, cam_b = _guessed_feet_pair(body)
    views = [person_from_joints(cam, guess, conf).model_copy(update={"source": "blazepose33"}) for cam in (cam_a, cam_b)]

    def pair(cfg):
        return multishot.fit_shot_change(body, cam_a, views[:1], cam_b, views[1:], cfg).pair(0, 0)

    without = pair(multishot.MultiShotConfig(min_joint_confidence={"blazepose33": 0.3}))
    split = pair(multishot.MultiShotConfig(shape_min_joint_confidence={"blazepose33": 0.3}))
    assert split.height_m == pytest.approx(without.height_m, abs=1e-6)
    feet_error = lambda p: float(np.linalg.norm(p.joints_a[feet] - guess[feet], axis=-1).mean())  # noqa: E731
    assert feet_error(split) < 0.5 * feet_error(without)
    assert multishot.MultiShotConfig().shape_min_joint_confidence == {}
    with pytest.raises(ValueError, match="unknown keypoint layouts"):
        multishot.MultiShotConfig(shape_min_joint_confidence={"blazepose": 0.3})


def test_confident_drops_the_joints_under_the_threshold():
    person = person_from_joints(look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9]), np.random.default_rng(0).normal(size=(23, 3)),
                                np.linspace(0.0, 1.0, 23))
    kept = confident(person, 0.5)
    assert np.array_equal(kept.conf() > 0, person.conf() >= 0.5)
    assert np.all(kept.xy()[kept.conf() == 0] == 0) and np.array_equal(kept.xy()[kept.conf() > 0], person.xy()[person.conf() >= 0.5])
    assert confident(person, 0.0) is person



def test_a_person_who_moved_between_the_frames_is_fitted_where_each_frame_saw_them(body):
    """A person walking 25 cm per frame gap: with glob_displacement and their within-shot image velocity, both
    bodies lie at their own frame's truth; E_glob alone puts both in between. A pair whose bodies disagree by far
    more than the prior still pays for it in its cost; a person with no track is triangulated as before."""
    truth = random_bodies(body, 1, seed=3)
    joints = body(truth).joints[0].double().numpy()
    step, dt = np.array([0.25, 0.0, 0.0]), 1.0 / 3.0
    cam_a = look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9])
    cam_b = look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9])
    pelvis = joints[list(skeleton.HIPS)].mean(0, keepdims=True)
    # within shot a the pelvis came from one step back; within shot b it goes on one step further
    vel_a = (cam_a.project(pelvis) - cam_a.project(pelvis - step)) / dt
    vel_b = (cam_b.project(pelvis + 2 * step) - cam_b.project(pelvis + step)) / dt

    def pair(moved, cfg, velocities=(None, None)):
        people_a, people_b = [person_from_joints(cam_a, joints)], [person_from_joints(cam_b, joints + moved)]
        return multishot.fit_shot_change(body, cam_a, people_a, cam_b, people_b, cfg, velocities_a=velocities[0],
                                         velocities_b=velocities[1], dt_s=dt).pair(0, 0)

    def errors(p, moved):
        return metrics.mpjpe(p.joints_a, joints), metrics.mpjpe(p.joints_b, joints + moved)

    moving = multishot.MultiShotConfig(glob_displacement=True)
    fitted = pair(step, moving, (vel_a, vel_b))
    assert max(errors(fitted, step)) < 0.04  # measured 12 / 34 mm
    assert max(errors(pair(step, moving, (vel_a, None)), step)) < 0.08  # one track: 53 / 62 mm
    tied = pair(step, multishot.MultiShotConfig(), (vel_a, vel_b))
    assert min(errors(tied, step)) > 0.15  # E_glob alone: 211 / 329 mm
    far = pair(4 * step, moving, (vel_a, vel_b))  # 1 m apart, the tracks say 25 cm: not absorbed, it costs
    assert far.cost > 4 * fitted.cost
    assert max(errors(pair(0 * step, moving), 0 * step)) < 0.02  # no track: the small default


def test_pelvis_velocities_follow_each_detections_own_track_forward_in_time():
    """Frame 1 holds two tracks in the other order than frame 0; each detection's velocity is its own track's pelvis
    move per second, forward in time from either side; a track missing from the other frame has none."""
    from services.humans import identity

    cam = look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9])
    base = np.zeros((skeleton.NUM_JOINTS, 3)) + np.linspace(0, 1, skeleton.NUM_JOINTS)[:, None] * [0.2, 0.1, 1.5]
    one, two = base, base + [1.0, 0.0, 0.0]
    step = np.array([0.1, 0.0, 0.0])
    people = [[person_from_joints(cam, one), person_from_joints(cam, two)],
              [person_from_joints(cam, two + step), person_from_joints(cam, one)]]
    local = {(0, 0): (0, 0), (0, 1): (0, 1), (1, 0): (0, 1), (1, 1): (0, 0)}
    times = np.array([2.0, 2.5])
    pelvis = lambda p: p.xy()[list(skeleton.HIPS)].mean(0)  # noqa: E731
    later = identity.pelvis_velocities(people, local, times, 1, 0)
    earlier = identity.pelvis_velocities(people, local, times, 0, 1)
    expected = (pelvis(people[1][0]) - pelvis(people[0][1])) / 0.5
    assert np.allclose(later[0], expected) and np.allclose(earlier[1], expected)
    assert np.allclose(later[1], 0.0) and np.linalg.norm(expected) > 1.0
    local[(1, 1)] = (0, 2)  # its own track is not in frame 0
    assert np.isnan(identity.pelvis_velocities(people, local, times, 1, 0)[1]).all()


def test_glob_rows_with_a_move_prior_give_the_energy_gradient(body):
    """E_glob with a displacement prior: its rows' J^T r is half the energy's gradient (finite differences, along the
    second body's root translation), and the energy is the plain E_glob's where the prior is zero."""
    from services.humans.body.so3 import rotvec_to_rotmat
    from services.humans.fit.config import FitConfig, FitStage, FitWeights
    from services.humans.fit.problem import PAIR_GLOB, FitContext, Problem, Vars
    from services.humans.fit.solvers import evaluate, linearize

    truth = random_bodies(body, 1, seed=3)
    cams = [look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9]), look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9])]
    weights = FitWeights(reproj=0.0, behind_camera=0.0, pose_l2=0.0, limits=0.0, glob=1.0)
    cfg = FitConfig(weights=weights, stages=(FitStage(iters=1, free=("root",)),))
    two = lambda a: np.repeat(np.asarray(a)[:, None], 2, 1)  # noqa: E731
    zero = np.zeros((1, 2, skeleton.NUM_JOINTS))
    mean, cov = np.array([[[0.1, -0.05, 0.02]]]), np.array([[[[0.04, 0.01, 0.0], [0.01, 0.02, 0.0], [0, 0, 0.01]]]])

    def at(dx: float, move):
        transl = two(truth.transl.double().numpy()) + [[0.0, 0.0, 0.0], [dx, 0.03, -0.02]]
        prob = Problem.build(PAIR_GLOB, [cams], np.zeros((1, 2, skeleton.NUM_JOINTS, 2)), zero, np.ones((1, 2)),
                             two(rotvec_to_rotmat(truth.orient).double().numpy()), transl,
                             truth.shape[:, None], body.num_pose, pose=two(truth.pose.double().numpy()),
                             dtype=body.dtype, shape_fixed=True, glob_move=move)
        ctx = FitContext(body, prob, cfg, body.shape_state(prob.shape[:, 0]))
        v = Vars(prob.orient, prob.transl, rotvec_to_rotmat(prob.pose), prob.shape)
        return ctx, v, evaluate(ctx, v, False)

    ctx, v, ev = at(0.0, (mean, cov))
    r, J = linearize(ctx, v, cfg.stages[0], ev, False, {})
    grad = 2 * torch.einsum("cn,cnp->cp", r, J)[0, 9]  # d energy / d the second root's x translation
    h = 1e-4
    fd = (at(h, (mean, cov))[2].energy - at(-h, (mean, cov))[2].energy) / (2 * h)
    assert abs(float(fd[0])) > 1.0 and abs(float(grad - fd[0])) < 1e-2 * abs(float(fd[0]))
    assert float((r**2).sum()) == pytest.approx(float(ev.energy[0]), rel=1e-4)
    plain = at(0.0, None)[2].energy
    assert float(at(0.0, (0 * mean, 0 * cov))[2].energy[0]) == pytest.approx(float(plain[0]), rel=1e-4)


def test_the_set_decides_between_standing_and_seated_fits_whose_costs_are_within_the_band(body, seated):
    """MultiShotConfig.seated_scene_band: where a pair's two fits cost within the band and one rests on the set by
    seated_scene_min_gap_m more (here the seated fit's hips on a seat, or its feet on the floor, while the standing
    fit's feet sink 10 cm into it), that one is kept though the cost alone (a margin the seated fit cannot win by)
    keeps the standing one; without the set, without a band, or with costs outside it, the cost decides."""
    from services.humans.fit import support as supports
    from services.humans.fit.init import seat_clearance, sole_clearance

    joints, cam_a, a, cam_b, b = seated
    up = np.array([0.0, 0.0, 1.0])
    floor = supports.SupportSurfaces(up, float(joints[:, 2].min() - sole_clearance(body)))  # the sitter's feet on it
    sofa = supports.with_seats(floor, joints[list(skeleton.HIPS)].mean(0)[None], seat_clearance(body), 0.3)
    for room, band, want in ((None, 100.0, False), (sofa, None, False), (sofa, 100.0, True), (floor, 100.0, True),
                             (sofa, 0.5, False)):
        cfg = multishot.MultiShotConfig(seated_margin=0.99, seated_scene_band=band)
        pair = multishot.fit_shot_change(body, cam_a, [a], cam_b, [b], cfg, support=room).pair(0, 0)
        assert pair.seated is want, (room is sofa, room is floor, band)


def test_a_fit_rests_on_the_set_by_its_feet_on_the_floor_or_a_sitters_hips_on_a_seat(body):
    """multishot.scene_residual: a standing body with its soles on the floor rests there (0); a sitter on a seat with
    its feet off the floor rests as a seated fit (its hips), not as a standing one (its feet's height); a standing
    body floating 30 cm up is 30 cm off."""
    from services.humans.fit import support as supports
    from services.humans.fit.init import seat_clearance, sole_clearance

    stand = body.zero_params(1)
    rest = body(stand, vertices="full")
    stand.transl = torch.tensor([[0.0, 0.0, -float(rest.vertices[0, :, 2].min())]])
    standing = body(stand).joints[0].double().numpy()
    sit = body.zero_params(1)
    sit.pose = torch.as_tensor(multishot.seated_start_pose(body, 1.5, 1.5)[None], dtype=body.dtype)
    sit.transl = torch.tensor([[1.5, 0.0, 0.9]])
    sitting = body(sit).joints[0].double().numpy()
    up = np.array([0.0, 0.0, 1.0])
    room = supports.with_seats(supports.SupportSurfaces(up, 0.0), sitting[list(skeleton.HIPS)].mean(0)[None],
                               seat_clearance(body), 0.3)
    joints = np.stack([standing, sitting, sitting, standing + [0.0, 0.0, 0.3]])[:, None].repeat(2, 1)  # [C,2,23,3]
    got = multishot.scene_residual(room, joints, np.array([False, True, False, False]), sole_clearance(body),
                                   seat_clearance(body))
    feet = sitting[:, 2].min() - sole_clearance(body)
    assert feet > 0.2
    assert got == pytest.approx([0.0, 0.0, feet, 0.3], abs=0.01)


def test_a_sitters_starting_height_comes_from_the_seated_body_not_the_rest_one(body):
    """init.init_from_points at the seated start pose (MultiShotConfig.seated_own_start): a 1.9 m sitter's joints,
    aligned with the rest body, read about 15 cm short; aligned with the seated body, within 5 cm."""
    from services.humans.fit.init import init_from_points

    pose = multishot.seated_start_pose(body, 1.5, 1.5)
    truth = body.zero_params(1)
    truth.shape = body.shape_for_height(torch.tensor([1.9])).reshape(1, -1)
    truth.pose = torch.as_tensor(pose[None], dtype=body.dtype)
    joints = body(truth).joints[0].double().numpy()
    weights = np.ones(len(joints))
    rest, own = (init_from_points(body, joints, weights, pose=p) for p in (None, pose))
    assert rest.height < 1.9 - 0.15
    assert abs(own.height - 1.9) < 0.05


def test_the_capped_disagreement_forgives_a_move_only_up_to_the_cap():
    """Two bodies the same but for a 50 cm shift: a prior that expects the shift forgives it all; a prior of 0 +- 10 cm
    capped at 2 deviations forgives 20 cm of it (30 cm stay in the cost); an uncapped prior (large cap) all of it."""
    rng = np.random.default_rng(0)
    body = rng.normal(size=(skeleton.NUM_JOINTS, 3))
    shift = np.array([0.5, 0.0, 0.0])
    joints = np.stack([body + shift, body])[None]  # joints a - joints b = the shift
    cov = np.eye(3)[None] * 0.1**2
    expected = multishot.capped_disagreement(joints, shift[None], cov, cap_sigmas=2.0)
    capped = multishot.capped_disagreement(joints, np.zeros((1, 3)), cov, cap_sigmas=2.0)
    free = multishot.capped_disagreement(joints, np.zeros((1, 3)), cov, cap_sigmas=100.0)
    assert expected[0] == pytest.approx(0.0, abs=1e-9)
    assert capped[0] == pytest.approx(0.3, abs=1e-6)
    assert free[0] == pytest.approx(0.0, abs=1e-9)
