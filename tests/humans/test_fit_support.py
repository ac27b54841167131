"""Support surfaces (floor and furniture tops) and the monocular depth they pin; left/right in fitting."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from evaluation.humans import metrics
from evaluation.humans.synthetic import look_at_camera as look_at
from evaluation.humans.synthetic import person_from_joints, random_bodies
from services.humans import skeleton
from services.humans.body.so3 import rotvec_to_rotmat
from services.humans.fit import support as supports
from services.humans.fit.config import (
    FitConfig,
    FitStage,
    FitWeights,
    MonocularConfig,
    SupportConfig,
)
from services.humans.fit.labelling import mirror
from services.humans.fit.monocular import fit_monocular
from services.humans.fit.problem import SINGLE, FitContext, Problem, Vars
from services.humans.fit.solvers import evaluate, linearize
from shared.geometry.conventions import level_camera_up
from shared.geometry.density_grid import DensityGrid


def _floor_grid(half: float = 5.0, step: float = 0.25, z: float = 0.0) -> np.ndarray:
    g = np.arange(-half, half + 1e-9, step)
    x, y = np.meshgrid(g, g)
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def test_floor_from_points_under_the_cameras():
    cam = look_at([0.5, -4.0, 1.6], [0.0, 0.0, 0.6])  # pitched down: its image-up is ~13 deg off gravity
    rng = np.random.default_rng(0)
    floor = _floor_grid() + rng.normal(0, 0.005, (1681, 3))
    ceiling = _floor_grid(z=2.6)[::1]  # as dense as the floor, above the camera: never the floor
    wall = np.stack([rng.uniform(-5, 5, 800), np.full(800, 5.0), rng.uniform(0, 2.6, 800)], 1)
    up = supports.cameras_up([cam])
    assert np.degrees(np.arccos(up @ [0, 0, 1])) > 5
    s = supports.from_points(np.concatenate([ceiling, floor, wall]), up, cameras=[cam])
    assert s is not None and abs(s.floor) < 0.01 and s.up @ [0, 0, 1] > np.cos(np.radians(0.5))
    assert np.allclose(s.below(np.array([[1.0, 1.0, 0.5], [-2.0, 3.0, 1.5]])), s.floor)
    assert supports.from_points(wall, up, cameras=[cam]) is None  # no horizontal plane: no floor


def test_support_from_density_grid_floor_and_table():
    grid = DensityGrid.from_box(np.array([-2.0, -2.0, -0.3]), np.array([2.0, 2.0, 2.0]), 0.05)
    centres = np.stack(np.meshgrid(*[np.arange(n) for n in grid.sigma.shape], indexing="ij"), -1).reshape(-1, 3)
    world = (centres @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]).reshape(*grid.sigma.shape, 3)
    sigma = np.zeros(grid.sigma.shape, np.float32)
    sigma[world[..., 2] <= 0.0] = 500.0  # the floor slab, top at z = 0
    table = (np.abs(world[..., 0] - 1.0) < 0.4) & (np.abs(world[..., 1]) < 0.3) & (world[..., 2] > 0.65) & (world[..., 2] <= 0.7)
    sigma[table] = 500.0
    grid = DensityGrid.create(sigma, grid.world_to_grid)
    cam = look_at([0.0, -3.5, 1.5], [0.0, 0.0, 0.8])
    s = supports.from_density(grid, supports.cameras_up([cam]), SupportConfig(), [cam])
    assert s is not None and s.source == "density_grid"
    assert abs(s.floor) < 0.04
    h = s.below(np.array([[1.0, 0.0, 0.75], [1.0, 0.0, 0.5], [-1.0, 0.0, 0.75]]))
    assert abs(h[0] - 0.7) < 0.04  # on the table
    assert abs(h[1] - s.floor) < 1e-9 and abs(h[2] - s.floor) < 1e-9  # under it, and beside it: the floor


def _standing(body, seed: int, height_slider: float):
    truth = random_bodies(body, 1, seed=seed, spread=0.0)
    truth.pose = 0.3 * truth.pose  # near standing
    truth.shape[:, body.shape_names.index("height")] = height_slider
    out = body.forward(truth, vertices="full")
    truth.transl[:, 2] -= float(out.vertices[0, :, 2].min())  # soles on the floor z = 0
    return truth, body(truth).joints.double().numpy()[0]


def test_floor_pins_monocular_depth(body):
    """A tall person, shape unknown: one view gives depth only through the assumed size; the floor fixes it."""
    _, joints = _standing(body, seed=3, height_slider=0.7)  # 2.01 m
    cam = look_at([0.4, -4.5, 1.5], [0.0, 0.0, 0.9])
    person = person_from_joints(cam, joints)
    floor = supports.from_points(_floor_grid(), supports.cameras_up([cam]), cameras=[cam])
    cfg = MonocularConfig(use_shape=False, use_structure=False, flip="off", use_support=True)
    depth = lambda j: cam.to_camera(j[[11, 12]].mean(0)[None])[0, 2]
    placed = fit_monocular(body, [cam], [person], None, cfg, support=floor)
    free = fit_monocular(body, [cam], [person], None, cfg)
    assert abs(depth(placed.joints[0]) - depth(joints)) < 0.05
    assert abs(depth(free.joints[0]) - depth(joints)) > 0.15  # without the floor the height prior guesses
    assert abs(float(placed.support_gap_m[0]) - float(joints[:, 2].min())) < 0.03  # the reported feet gap
    assert free.support_gap_m is None


def test_support_rows_give_the_energy_gradient(body):
    """The ground-contact term's least-squares rows are its linearisation: J^T r is half the energy's
    gradient (IRLS weights are the robust kernel's derivative), checked by finite differences."""
    truth, joints = _standing(body, seed=4, height_slider=0.5)
    cam = look_at([0.4, -4.5, 1.5], [0.0, 0.0, 0.9])
    person = person_from_joints(cam, joints)
    floor = supports.SupportSurfaces(np.array([0, 0, 1.0]), 0.12)  # raised: some joints below it, the rest above
    weights = FitWeights(reproj=0.0, behind_camera=0.0, pose_l2=0.0, limits=0.0, support=1.0)
    cfg = FitConfig(weights=weights, stages=(FitStage(iters=1, free=("root",)),))
    k, c = np.asarray(person.joints)[None, None], np.asarray(person.confidence)[None, None]

    def at(dz: float):
        transl = truth.transl.double().numpy()[:, None] + [0.0, 0.0, dz]
        prob = Problem.build(SINGLE, [[cam]], k, c, np.array([[person.scale()]]),
                             rotvec_to_rotmat(truth.orient).double().numpy()[:, None], transl, truth.shape[:, None],
                             body.num_pose, pose=truth.pose.double().numpy()[:, None], dtype=body.dtype,
                             shape_fixed=True, support=floor, contact=np.ones((1, 1)), clearance=0.015)
        ctx = FitContext(body, prob, cfg, body.shape_state(prob.shape[:, 0]))
        v = Vars(prob.orient, prob.transl, rotvec_to_rotmat(prob.pose), prob.shape)
        return ctx, v, evaluate(ctx, v, False)

    ctx, v, ev = at(0.0)
    r, J = linearize(ctx, v, cfg.stages[0], ev, False, {})
    grad = 2 * torch.einsum("cn,cnp->cp", r, J)[0, 3:6]  # d energy / d root translation
    h = 1e-3
    fd = (at(h)[2].energy - at(-h)[2].energy) / (2 * h)
    assert float(ev.energy[0]) > 1.0 and float(fd[0]) < 0  # joints sunk below the support: up lowers it
    assert abs(float(grad[2] - fd[0])) < 1e-2 * abs(float(fd[0])) and abs(float(grad[0])) < 1e-3 * abs(float(fd[0]))


def test_swapped_skeleton_is_fitted_in_the_right_labelling_where_mirrors_are_kept(body):
    """flip_keep_mirror (off by default: on detected 2D the kept mirrors were wrong bodies) mends a swapped
    detection the front end let through; off, the mirror is a start only and never kept."""
    truth, joints = _standing(body, seed=5, height_slider=0.5)
    truth.orient[:, 2] = 0.3  # roughly facing the camera
    joints = body(truth).joints.double().numpy()[0]
    cam = look_at([0.4, -4.5, 1.5], [0.0, 0.0, 0.9])
    swapped = mirror(person_from_joints(cam, joints))
    assert np.allclose(np.asarray(swapped.joints)[skeleton.JOINT_INDEX["left_wrist"]],
                       cam.project(joints[skeleton.JOINT_INDEX["right_wrist"]][None])[0])
    shape = truth.shape
    fixed = fit_monocular(body, [cam], [swapped], shape, MonocularConfig(use_structure=False, flip_keep_mirror=True))
    as_is = fit_monocular(body, [cam], [swapped], shape, MonocularConfig(use_structure=False, flip="off"))
    start_only = fit_monocular(body, [cam], [swapped], shape, MonocularConfig(use_structure=False))
    assert bool(fixed.flipped[0]) and not bool(as_is.flipped[0])
    assert not bool(start_only.flipped[0])  # a mirror that is a start only is never kept
    assert metrics.mpjpe(fixed.joints[0], joints) < 0.1
    assert metrics.mpjpe(as_is.joints[0], joints) > metrics.mpjpe(fixed.joints[0], joints) + 0.05


def test_swapped_detection_at_a_shot_change_is_fitted_mirrored(body):
    from services.humans.fit import multishot

    truth = random_bodies(body, 2, seed=3)
    joints = body(truth).joints.double().numpy()
    cam_a = look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9])
    cam_b = look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9])
    people_a = [person_from_joints(cam_a, j) for j in joints]
    people_b = [mirror(person_from_joints(cam_b, joints[0])), person_from_joints(cam_b, joints[1])]
    on = multishot.fit_shot_change(body, cam_a, people_a, cam_b, people_b)
    off = multishot.fit_shot_change(body, cam_a, people_a, cam_b, people_b, multishot.MultiShotConfig(flip=False))
    assert on.pair(0, 0).flipped == (False, True) and on.pair(1, 1).flipped == (False, False)
    assert on.cost[0, 0] < 0.03 < off.cost[0, 0]
    assert metrics.mpjpe(on.pair(0, 0).joints_b, joints[0]) < 0.03
    assert min(on.cost[0, 1], on.cost[1, 0]) > 20 * on.cost[0, 0]  # other people stay expensive either way


def _set_grid(boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]]) -> DensityGrid:
    """A density grid (5 cm voxels) holding a floor slab (top z = 0) and the given matter boxes (lo, hi)."""
    grid, world, sigma = _solid_floor(0.05)
    for lo, hi in boxes:
        sigma[np.all((world >= np.array(lo)) & (world <= np.array(hi)), -1)] = 500.0
    return DensityGrid.create(sigma, grid.world_to_grid)


def test_feet_hidden_behind_furniture_are_no_ground_contact(body):
    """A foot's 2D behind a table is the detector's guess: its floor point is hidden from the camera, so it
    holds no depth; a foot in the open still does."""
    from services.humans.fit.init import contact_flags, sole_clearance

    cam = look_at([0.0, -3.5, 1.5], [0.0, 0.0, 0.5])
    table = ((-0.6, -1.2, 0.38), (0.6, -0.6, 0.45))  # between the camera and the floor at y = 0
    s = supports.from_density(_set_grid([table]), supports.cameras_up([cam]), SupportConfig(), [cam])
    assert s is not None and s.matter is not None
    behind, open_floor = np.array([0.0, 0.0, 0.0]), np.array([1.3, 0.0, 0.0])
    assert list(s.hidden(cam.center, np.stack([behind, open_floor]))) == [True, False]
    _, joints = _standing(body, seed=3, height_slider=0.5)
    flags = []
    for x in (0.0, 1.3):  # the person behind the table, then beside it
        person = person_from_joints(cam, joints + [x, 0.0, 0.0])
        k, c = np.asarray(person.joints)[None], np.asarray(person.confidence)[None]
        flags.append(contact_flags(body, [cam], k, c, s, sole_clearance(body))[0])
    assert flags == [0.0, 1.0]


def test_seated_person_lands_on_the_seat_not_the_floor(body):
    """A sitter whose feet are hidden, fitted with a shape 20 cm too short: body size alone puts them ~0.6 m
    too near; the seat under the hips pins the depth."""
    from services.humans.fit.init import HIPS
    from shared.synthetic.sitcom.cast import Cast

    seat = ((-1.0, -0.3, 0.0), (1.0, 0.45, 0.45))
    cam = look_at([1.8, -3.6, 1.4], [0.0, 0.0, 0.6])
    s = supports.from_density(_set_grid([seat]), supports.cameras_up([cam]), SupportConfig(), [cam])
    truth = body.zero_params(1)
    truth.shape[:, body.shape_names.index("height")] = 0.7  # ~2.0 m
    truth.pose = torch.as_tensor(Cast.base_pose(seated=True)[None], dtype=body.dtype)
    hips = body(truth).joints.double().numpy()[0, list(HIPS)].mean(0)
    truth.transl = torch.as_tensor([[0.0, -hips[1], 0.45 + 0.09 - hips[2]]], dtype=body.dtype)  # hips 9 cm above the seat
    joints = body(truth).joints.double().numpy()[0]
    conf = np.ones(23)
    conf[list(skeleton.joints("left_ankle", "right_ankle")) + list(skeleton.FEET)] = 0.0  # behind a table
    person = person_from_joints(cam, joints, conf)
    short = body.default_shape(1)  # the average body, ~1.7 m
    def depth(j):
        return cam.to_camera(j[list(HIPS)].mean(0)[None])[0, 2]

    cfg = MonocularConfig(use_structure=False, flip="off")
    seated = fit_monocular(body, [cam], [person], short, cfg, support=s)
    by_size = fit_monocular(body, [cam], [person], short, cfg.model_copy(update={"seat": False}), support=s)
    err_size, err_seat = (abs(depth(f.joints[0]) - depth(joints)) for f in (by_size, seated))
    assert err_size > 0.5
    # One view meets the seat at a grazing angle (6 cm of height is 30 cm of depth here), and the fixed short
    # shape still pulls the body nearer: the seat halves the error at least, and the hips rest on it.
    assert err_seat < 0.5 * err_size
    hip = seated.joints[0, list(HIPS)].mean(0)
    assert abs(float(s.below(hip[None])[0]) - 0.45) < 0.05 and float(s.gap(hip[None])[0]) < 0.2


def test_a_seat_is_a_top_at_seat_height():
    """The hips' ray meets a seat top 45 cm up at the hips' point; a top 90 cm up (a sofa's back) is no seat."""
    cam = look_at([0.0, -3.5, 1.6], [0.0, 0.0, 0.5])
    for top in (0.45, 0.9):
        s = supports.from_density(_set_grid([((-1.0, -0.5, 0.0), (1.0, 1.5, top))]), supports.cameras_up([cam]),
                                  SupportConfig(), [cam])
        hips = np.array([0.0, 0.0, top + 0.11])
        got = s.seat_point(cam.center, hips - cam.center, 0.11)
        assert (got is not None) == (top < 0.8)
        if got is not None:
            assert np.linalg.norm(got - hips) < 0.25
        assert s.seat_point(cam.center, hips - cam.center, 0.11, heights=(0.25, 1.0)) is not None


def test_level_cameras_give_gravity_whatever_their_pitch():
    """Cameras pitched 10-25 deg down, looking from three directions: their mean image-up tilts by the mean
    pitch, the level-camera up does not; one viewing direction leaves it open (None)."""
    cams = [look_at([3.5 * np.sin(a), -3.5 * np.cos(a), h], [0.0, 0.0, 0.4]) for a, h in ((-0.6, 1.6), (0.0, 2.0), (0.7, 1.4))]
    mean_up = -np.mean([c.R[1] for c in cams], axis=0)
    assert np.degrees(np.arccos(mean_up @ [0, 0, 1] / np.linalg.norm(mean_up))) > 8
    up = supports.cameras_up(cams)
    assert np.degrees(np.arccos(np.clip(up @ [0, 0, 1], -1, 1))) < 0.01
    assert level_camera_up(supports.c2ws(cams[1:2] * 3)) is None
    assert np.allclose(supports.cameras_up(cams, level=False), mean_up / np.linalg.norm(mean_up))  # the old up


def test_one_up_rule_for_the_support_and_the_analytics_floor():
    """Three cameras 7.5 deg of yaw apart, pitched down: too close for a level up (one rule, `conventions.camera_up`), so
    the humans stage's support and the analytics' floor both take the mean up made perpendicular to the mean right
    axis."""
    from services.analytics.inputs import find_floor
    from shared.contracts.humans import HumansFile

    cams = [look_at([4.0 * np.sin(a), -4.0 * np.cos(a), 1.8], [0.0, 0.0, 0.6]) for a in (-0.13, 0.0, 0.13)]
    assert level_camera_up(supports.c2ws(cams)) is None
    empty = HumansFile(body_model="anny", joint_names=[], pose_bones=[], shape_names=[], structure_term=False, frames=[])
    analytics_up = find_floor(cams, empty, None).up
    assert np.allclose(analytics_up, supports.cameras_up(cams))
    mean_up = -np.mean([c.R[1] for c in cams], axis=0)
    mean_up /= np.linalg.norm(mean_up)
    assert analytics_up @ mean_up > np.cos(np.radians(1.0))


def _solid_floor(voxel: float) -> tuple[DensityGrid, np.ndarray, np.ndarray]:
    """A 4 x 4 x 2.3 m grid of `voxel` with its matter below z = 0: (grid, each voxel's world centre, its sigma)."""
    grid = DensityGrid.from_box(np.array([-2.0, -2.0, -0.3]), np.array([2.0, 2.0, 2.0]), voxel)
    centres = np.stack(np.meshgrid(*[np.arange(n) for n in grid.sigma.shape], indexing="ij"), -1).reshape(-1, 3)
    world = (centres @ grid.grid_to_world[:3, :3].T + grid.grid_to_world[:3, 3]).reshape(*grid.sigma.shape, 3)
    sigma = np.zeros(grid.sigma.shape, np.float32)
    sigma[world[..., 2] <= 0.0] = 500.0
    return grid, world, sigma


def test_density_floor_under_fog_is_the_floor():
    """A NeRF floor with fog on parts of it (matter up to 25 cm above the floor) and a pitched camera rig: the floor
    is level and at its true height, not tilted through the fog nor raised to its median."""
    grid, world, sigma = _solid_floor(0.09)
    rng = np.random.default_rng(1)
    fog_top = np.where(rng.random(world.shape[:2]) < 0.8, rng.uniform(0.0, 0.25, world.shape[:2]), -1.0)
    fog_top += 0.08 * (world[..., 0, 1] + 2.0) / 4.0  # thicker towards the back: a tilted plane fits it best
    sigma[world[..., 2] <= fog_top[..., None]] = 500.0
    grid = DensityGrid.create(sigma, grid.world_to_grid)
    cams = [look_at([3.0 * np.sin(a), -3.5 * np.cos(a), 1.5], [0.0, 0.5, 0.3]) for a in (-0.7, 0.0, 0.6)]
    s = supports.from_density(grid, supports.cameras_up(cams), SupportConfig(), cams)
    assert s is not None and s.up @ [0, 0, 1] > np.cos(np.radians(0.1))
    assert abs(s.floor) < 0.05
    median = supports.from_density(grid, supports.cameras_up(cams), SupportConfig(floor_quantile=0.5), cams)
    assert median is not None and median.floor > 0.06  # the fog's median: what a floor through the layer gets


def test_density_floor_under_a_thick_fog_slab():
    """A fuzzy NeRF floor (a fog slab up to 45 cm over most of it, as the seed-11 demo's depth-supervised grid), with
    `floor_slab_fraction`: the floor is its lowest dense band, not the slab's densest band, and no top inside the
    slab is a seat; a table above the slab still is."""
    grid, world, sigma = _solid_floor(0.05)
    rng = np.random.default_rng(2)
    patch = np.floor((world[..., 0, :2] + 2.0) / 0.2).astype(int)  # fog in 20 cm patches
    n = patch.max() + 1
    fog_top = np.where(rng.random((n, n)) < 0.85, rng.uniform(0.0, 0.45, (n, n)), -1.0)[patch[..., 0], patch[..., 1]]
    sigma[world[..., 2] <= fog_top[..., None]] = 500.0
    table = (np.abs(world[..., 0] - 1.0) < 0.4) & (np.abs(world[..., 1]) < 0.3) & (world[..., 2] > 0.65) & (world[..., 2] <= 0.7)
    sigma[table] = 500.0
    grid = DensityGrid.create(sigma, grid.world_to_grid)
    cams = [look_at([3.0 * np.sin(a), -3.5 * np.cos(a), 1.5], [0.0, 0.5, 0.3]) for a in (-0.7, 0.0, 0.6)]
    old = supports.from_density(grid, supports.cameras_up(cams), SupportConfig(), cams)
    assert old is not None and old.floor > 0.1  # the default: the slab's densest band
    s = supports.from_density(grid, supports.cameras_up(cams), SupportConfig(floor_slab_fraction=0.5), cams)
    assert s is not None and s.up @ [0, 0, 1] > np.cos(np.radians(0.1))
    assert abs(s.floor) < 0.05
    fogged = np.argwhere(fog_top > 0.3)
    fogged = fogged[np.abs(world[fogged[:, 0], 0, 0, 0] - 1.0) > 0.6][:50]
    over_fog = world[fogged[:, 0], fogged[:, 1], 0] * [1, 1, 0] + [0, 0, 0.5]  # feet just above the fog's tops
    assert np.allclose(s.below(over_fog), s.floor)
    assert abs(s.below(np.array([1.0, 0.0, 0.75])) - 0.7) < 0.06



def test_a_grid_floor_far_from_the_people_floor_gives_way():
    """A grid whose floor sits 28 cm up (the seed-11 demo's depth-supervised quick NeRF: its plain floor has no SfM
    point) with a table: the multi-shot people's floor replaces it, the table stays a raised top; a grid floor within
    the check, or one from the SfM points, is kept."""
    grid, world, sigma = _solid_floor(0.05)
    sigma[world[..., 2] <= 0.28] = 500.0
    table = (np.abs(world[..., 0] - 1.0) < 0.4) & (np.abs(world[..., 1]) < 0.3) & (world[..., 2] > 0.65) & (world[..., 2] <= 0.7)
    sigma[table] = 500.0
    grid = DensityGrid.create(sigma, grid.world_to_grid)
    cams = [look_at([3.0 * np.sin(a), -3.5 * np.cos(a), 1.5], [0.0, 0.5, 0.3]) for a in (-0.7, 0.0, 0.6)]
    s = supports.from_density(grid, supports.cameras_up(cams), SupportConfig(), cams)
    assert s is not None and abs(s.floor - 0.3) < 0.05
    people = supports.SupportSurfaces(s.up, 0.01, source="people")
    checked = supports.floor_checked(s, people, 0.15)
    assert checked.floor == 0.01 and abs(checked.below(np.array([1.0, 0.0, 0.75])) - 0.7) < 0.06
    assert supports.floor_checked(s, supports.SupportSurfaces(s.up, 0.2, source="people"), 0.15) is s
    assert supports.floor_checked(s, None, 0.15) is s
    points = dataclasses.replace(s, source="points")
    assert supports.floor_checked(points, people, 0.15) is points


def test_a_fit_that_missed_its_facing_is_not_mirrored(body):
    """Labels right, the first fit started facing away (as a heading search on the rest pose can): the mirrored
    labelling, fitted from there, wins over it without any swap. Fitted again from the mirrored fit turned round,
    the labels as they are win back, and the body faces the camera."""
    from services.humans.fit.init import rigidly_moved

    truth, _ = _standing(body, seed=5, height_slider=0.5)
    truth.orient[:, 2] = 0.3
    joints = body(truth).joints.double().numpy()[0]
    cam = look_at([0.4, -4.5, 1.5], [0.0, 0.0, 0.9])
    person = person_from_joints(cam, joints)
    pivot = joints[list(skeleton.HIPS)].mean(0)
    R = np.diag([-1.0, -1.0, 1.0])  # turned round about the vertical
    away = rigidly_moved(body, truth, R, pivot - R @ pivot)
    cfg = MonocularConfig(use_structure=False, flip_keep_mirror=True)  # a winning mirror kept: how it is checked
    unchecked = fit_monocular(body, [cam], [person], truth.shape, cfg.model_copy(update={"flip_turned_check": False}), init=away)
    checked = fit_monocular(body, [cam], [person], truth.shape, cfg, init=away)
    off = fit_monocular(body, [cam], [person], truth.shape, cfg.model_copy(update={"flip": "off"}), init=away)
    restart = fit_monocular(body, [cam], [person], truth.shape, cfg.model_copy(update={"flip_keep_mirror": False}),
                            init=away)
    assert bool(unchecked.flipped[0]) and metrics.mpjpe(unchecked.joints[0], joints) > 0.15
    assert not bool(checked.flipped[0]) and metrics.mpjpe(checked.joints[0], joints) < 0.1
    # A mirror kept never but fitted as a start (flip_keep_mirror off) mends the missed facing too.
    assert metrics.mpjpe(off.joints[0], joints) > 0.12
    assert not bool(restart.flipped[0]) and metrics.mpjpe(restart.joints[0], joints) < 0.1


def test_a_sitter_placed_from_two_views_marks_the_seat_the_grid_missed():
    """A floor-only support (the NeRF found no sofa) gets a seat under a multi-shot sitter's hips: the hips' ray
    of a monocular frame meets it at the hips, the table top the grid did find is kept, and away from the sitter
    the floor still holds."""
    table = ((0.6, -0.3, 0.0), (1.4, 0.3, 0.7))
    cam = look_at([0.0, -3.5, 1.6], [0.0, 0.0, 0.5])
    s = supports.from_density(_set_grid([table]), supports.cameras_up([cam]), SupportConfig(), [cam])
    hips = np.array([-1.2, 0.4, 0.56])
    assert s.seat_point(cam.center, hips - cam.center, 0.11) is None
    seated = supports.with_seats(s, hips[None], 0.11, 0.3)
    got = seated.seat_point(cam.center, hips - cam.center, 0.11)
    assert got is not None and np.linalg.norm(got - hips) < 0.1
    assert abs(float(seated.below(np.array([[1.0, 0.0, 0.75]]))[0]) - s.below(np.array([[1.0, 0.0, 0.75]]))[0]) < 1e-9
    assert abs(float(seated.below(np.array([[-1.2, 0.4, 0.5]]))[0]) - 0.45) < 1e-6
    assert float(seated.below(np.array([[-1.2, 1.2, 0.5]]))[0]) == s.floor


def test_a_floor_under_the_people_placed_from_two_views(body):
    """No floor in the set's grid or points: the feet of the multi-shot fits give it, standing or sitting, the sole
    `clearance` under their lowest joints; one person is not enough."""
    from shared.synthetic.sitcom.cast import Cast

    standing = body.zero_params(2)
    standing.transl = torch.as_tensor([[0.0, 0.0, 0.0], [1.5, 0.5, 0.0]], dtype=body.dtype)
    sitting = body.zero_params(1)
    sitting.pose = torch.as_tensor(Cast.base_pose(seated=True)[None], dtype=body.dtype)
    joints = np.concatenate([body(standing).joints.double().numpy(), body(sitting).joints.double().numpy()])
    up = np.array([0.0, 0.0, 1.0])
    clearance = 0.015
    lowest = (joints @ up).min(1)
    cfg = SupportConfig(people_floor_min=2)
    assert supports.from_people(joints, up, clearance) is None  # off by default
    floor = supports.from_people(joints + np.array([0.0, 0.0, 0.8]), up, clearance, cfg)
    assert floor is not None and floor.source == "people"
    assert abs(floor.floor - (float(np.median(lowest)) + 0.8 - clearance)) < 1e-9
    assert abs(floor.floor - (float(lowest[:2].mean()) + 0.8 - clearance)) < 0.05  # the sitter's feet rest there too
    assert supports.from_people(joints[:1], up, clearance, cfg) is None


def test_a_small_grids_fog_slab_stops_under_its_seats():
    """Few tops (20 on the floor, 10 on a seat at 0.45 m): the slab's bar is at least 2 tops, so the gap above the
    floor ends the slab and the seat stays a seat."""
    rng = np.random.default_rng(0)
    tops = np.concatenate([np.c_[rng.uniform(-1, 1, (20, 2)), np.zeros(20)],
                           np.c_[rng.uniform(-0.2, 0.2, (10, 2)), np.full(10, 0.45)]])
    floor, slab_top = supports._level_floor(tops, np.array([0.0, 0.0, 1.0]), SupportConfig(floor_slab_fraction=0.5),
                                            0.05, None)
    assert abs(floor) < 1e-6 and slab_top < 0.45


def test_a_thin_faint_floor_and_table_are_found_by_rays_cast_down():
    """A depth-supervised NeRF's surfaces: thin and of low density (one 5 cm voxel at sigma 15: no 2 cm step is half
    opaque, yet a ray through it is stopped). The voxel rule finds nothing; rays cast down find the floor and the
    table top at their heights."""
    grid, world, sigma = _solid_floor(0.05)
    sigma[:] = 0.0
    sigma[np.abs(world[..., 2] + 0.025) < 0.03] = 15.0  # the floor: one layer, top at z = 0
    table = (np.abs(world[..., 0] - 1.0) < 0.4) & (np.abs(world[..., 1]) < 0.3) & (np.abs(world[..., 2] - 0.675) < 0.03)
    sigma[table] = 15.0
    grid = DensityGrid.create(sigma, grid.world_to_grid)
    cam = look_at([0.0, -3.5, 1.5], [0.0, 0.0, 0.8])
    assert supports.from_density(grid, supports.cameras_up([cam]), SupportConfig(), [cam]) is None
    s = supports.from_density(grid, supports.cameras_up([cam]), SupportConfig(tops="rays"), [cam])
    assert s is not None and s.source == "density_grid" and abs(s.floor) < 0.05
    h = s.below(np.array([[1.0, 0.0, 0.8], [-1.0, 0.0, 0.8]]))
    assert abs(h[0] - 0.7) < 0.05 and abs(h[1] - s.floor) < 1e-9  # the table top; beside it, the floor
