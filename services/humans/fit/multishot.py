"""Multi-shot fitting across a shot change t -> t+1, for every candidate pair (person i at t, person j at t+1).

All M x N candidate pairs are fitted in one batch. Modes:

* ``calibrated``: both cameras known (K and extrinsics, one world). Each pair is two bodies sharing
  one shape, each reprojected into its own camera, tied by E_glob (world joints agree).
  Initialised from DLT triangulation of the pair's joints.
* ``partial``: intrinsics known, extrinsics unknown. The two bodies share shape *and* pose, each has
  its own root (orientation + translation) in its own camera frame; no E_glob.
* ``uncalibrated``: no calibration; focal = focal_factor * max(width, height). Every detection is
  fitted on its own, then each pair's joints are aligned by a similarity and compared.

A pair's cost = mean over both views of the normalised reprojection error (mean joint error / person
size, each joint capped) + glob_cost_weight * joint disagreement / body height (world distance for
``calibrated``, after alignment for ``uncalibrated``, none for ``partial``).

Moving people (calibrated, `glob_displacement`): the frames either side of a change are apart in time, so the
two bodies may differ by one shared displacement with a Gaussian prior from each detection's within-shot 2D pelvis
velocity (`velocities_a`, `velocities_b`, px/s) times the frames' time apart (`dt_s`): `displacement_prior`. The
disagreement in the cost is taken after a displacement capped by that prior (`capped_disagreement`).

Left/right (calibrated): a detection with its sides swapped cannot agree with a correct one in 3D (the
body would be its mirror image), so its pairs cost more. Pairs costing over `flip_cost` are fitted again,
in one batch, with either detection's labelling mirrored; the cheapest labelling is kept (`PairFit.flipped`).
Only each detection's cheapest pair is tried (at most M + N pairs, not M x N): a wrong person stays
wrong in either labelling.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch

from services.humans import skeleton
from services.humans.body.interface import BodyModel, BodyParams
from services.humans.body.so3 import rotvec_to_rotmat
from services.humans.cameras import Camera, triangulate_dlt
from services.humans.fit.config import FitConfig, Mode, MultiShotConfig
from services.humans.fit.init import (
    CONTACT_JOINTS,
    RootInit,
    best_heading,
    heading_candidates,
    init_from_points,
    monocular_hypotheses,
    seat_clearance,
    sole_clearance,
)
from services.humans.fit.labelling import mirror
from services.humans.fit.problem import (
    ONE_BODY_TWO_VIEWS,
    PAIR_GLOB,
    PAIR_SHARED_POSE,
    SINGLE,
    FitResult,
    Problem,
)
from services.humans.fit.solvers import fit
from services.humans.fit.structure import StructureTerm
from services.humans.fit.support import SupportSurfaces
from services.humans.keypoints.io import confident, stack
from shared.contracts.keypoints import PersonKeypoints
from shared.geometry.similarity import umeyama


@dataclasses.dataclass
class PairFit:
    i: int
    j: int
    cost: float
    reproj_norm: tuple[float, float]  # view a, view b
    reproj_px: tuple[float, float]
    agreement_m: float  # calibrated: world joint distance; uncalibrated: after similarity alignment; partial: 0
    height_m: float
    params_a: BodyParams  # batch 1
    params_b: BodyParams
    joints_a: np.ndarray  # [23,3] in `frame`
    joints_b: np.ndarray
    frame: Literal["world", "camera"]  # camera: each body in its own view's camera frame
    flipped: tuple[bool, bool] = (False, False)  # detection a's / b's left-right labels fitted swapped
    seated: bool = False  # the pair's fit started from the seated pose (`seated_start_pose`) and kept it, cheaper


@dataclasses.dataclass
class MultiShotResult:
    mode: Mode
    cost: np.ndarray  # [M,N], inf where a pair could not be fitted
    pairs: list[list[PairFit | None]]
    seconds: float

    def pair(self, i: int, j: int) -> PairFit | None:
        return self.pairs[i][j]


def fit_shot_change(
    model: BodyModel,
    cam_a: Camera,
    people_a: Sequence[PersonKeypoints],
    cam_b: Camera,
    people_b: Sequence[PersonKeypoints],
    config: MultiShotConfig | None = None,
    structure: StructureTerm | None = None,
    velocities_a: np.ndarray | None = None,
    velocities_b: np.ndarray | None = None,
    dt_s: float | None = None,
    support: SupportSurfaces | None = None,
) -> MultiShotResult:
    """Fit all M x N candidate pairs between two shots' frames (see module docstring); `structure`: E_structure
    of the set (calibrated mode, `use_structure`, `structure_weight`); `velocities_a` [M,2], `velocities_b` [N,2]: each
    detection's pelvis velocity in its image within its shot (px/s, nan: unknown) and `dt_s` the frames' time apart,
    read with `glob_displacement`; `support`: the set's floor and seats, which decide between a pair's standing and seated
    fits where their costs are within `seated_scene_band` (calibrated mode, `scene_residual`)."""
    cfg = config or MultiShotConfig()
    t0 = time.perf_counter()
    M, N = len(people_a), len(people_b)
    empty = MultiShotResult(cfg.mode, np.full((M, N), np.inf), [[None] * N for _ in range(M)], 0.0)
    if M == 0 or N == 0:
        return empty
    people_a, people_b = ([feet_confident(confident(p, cfg.min_joint_confidence.get(p.source, 0.0)),
                                          cfg.min_foot_confidence.get(p.source, 0.0)) for p in people]
                          for people in (people_a, people_b))
    if cfg.mode == "calibrated":
        moves = None
        if cfg.glob_displacement and cfg.calibrated_bodies == "glob":  # image moves over the frames' time apart
            moves = tuple(np.full((n, 2), np.nan) if v is None or dt_s is None else np.asarray(v, float).reshape(n, 2) * dt_s
                          for v, n in ((velocities_a, M), (velocities_b, N)))
        result = _calibrated(model, cam_a, people_a, cam_b, people_b, cfg, structure=structure, moves=moves,
                             support=support)
        if cfg.flip:
            result = _mirrored_labellings(model, cam_a, people_a, cam_b, people_b, cfg, result, structure, moves, support)
    elif cfg.mode == "partial":
        result = _partial(model, Camera.intrinsics_only(cam_a.K, cam_a.width, cam_a.height), people_a,
                          Camera.intrinsics_only(cam_b.K, cam_b.width, cam_b.height), people_b, cfg)
    else:
        result = _uncalibrated(model, Camera.heuristic(cam_a.width, cam_a.height, cfg.focal_factor), people_a,
                               Camera.heuristic(cam_b.width, cam_b.height, cfg.focal_factor), people_b, cfg)
    result.seconds = time.perf_counter() - t0
    return result


def feet_confident(person: PersonKeypoints, min_confidence: float) -> PersonKeypoints:
    """The same detection with its ankles and feet (init.CONTACT_JOINTS) under `min_confidence` missing (confidence 0,
    pixels 0); the other joints as they are."""
    return confident(person, min_confidence, CONTACT_JOINTS)


def _per_layout(values: dict[str, float], people_a: Sequence[PersonKeypoints], people_b: Sequence[PersonKeypoints],
                ii: np.ndarray, jj: np.ndarray) -> np.ndarray:
    """[C, 2] each pair's two detections' value from a per-layout setting (PersonKeypoints.source; others: 0)."""
    a, b = (np.array([values.get(p.source, 0.0) for p in people], float) for people in (people_a, people_b))
    return np.stack([a[ii], b[jj]], 1)


def _pairs_arrays(people_a, people_b, pairs: tuple[np.ndarray, np.ndarray] | None = None):
    """Pair indices (all M x N, or `pairs`) and their stacked keypoints, confidences and sizes."""
    ka, ca, sa = stack(people_a)
    kb, cb, sb = stack(people_b)
    M, N = len(ka), len(kb)
    if pairs is None:
        ii, jj = np.meshgrid(np.arange(M), np.arange(N), indexing="ij")
        ii, jj = ii.reshape(-1), jj.reshape(-1)
    else:
        ii, jj = pairs
    kp = np.stack([ka[ii], kb[jj]], 1)
    cf = np.stack([ca[ii], cb[jj]], 1)
    sc = np.stack([sa[ii], sb[jj]], 1)
    return ii, jj, kp, cf, sc


def _quick_pick(model: BodyModel, cams: Sequence[Camera], kp: np.ndarray, cf: np.ndarray, sc: np.ndarray, orients: np.ndarray, transls: np.ndarray) -> int:
    """The candidate root whose canonical body reprojects best in the given views (no optimisation)."""
    canon = model.canonical_joints(model.default_shape(1))[0].double().numpy()
    best, best_err = 0, np.inf
    for h, (R, t) in enumerate(zip(orients, transls)):
        pts = canon @ R.T + t
        err = 0.0
        for cam, k, c, s in zip(cams, kp, cf, sc):
            depth = cam.to_camera(pts)[:, 2]
            e = np.minimum(np.linalg.norm(cam.project(pts) - k, axis=-1) / s, 1.0)
            e = np.where(depth > 0, e, 1.0)
            err += float((c * e).sum() / max(c.sum(), 1e-6))
        if err < best_err:
            best, best_err = h, err
    return best


def _mirrored_labellings(model, cam_a, people_a, cam_b, people_b, cfg: MultiShotConfig, result: MultiShotResult,
                         structure: StructureTerm | None = None,
                         moves: tuple[np.ndarray, np.ndarray] | None = None,
                         support: SupportSurfaces | None = None) -> MultiShotResult:
    """Each detection's cheapest pair (its row's or column's minimum: the pair it could be matched in),
    where it costs over `flip_cost`, fitted with a's, then b's, labelling mirrored (one batch); the
    cheapest labelling of each pair is kept."""
    M, N = len(people_a), len(people_b)
    cost = result.cost
    finite = np.isfinite(cost)
    best = np.where(finite, cost, np.inf)
    nearest = (best == best.min(1, keepdims=True)) | (best == best.min(0, keepdims=True))
    ii, jj = np.nonzero(finite & nearest & (cost > cfg.flip_cost))
    if not len(ii):
        return result
    both_a = list(people_a) + [mirror(p) for p in people_a]
    both_b = list(people_b) + [mirror(p) for p in people_b]
    pairs = (np.concatenate([ii + M, ii]), np.concatenate([jj, jj + N]))
    moves = None if moves is None else tuple(np.concatenate([m, m]) for m in moves)
    again = _calibrated(model, cam_a, both_a, cam_b, both_b, cfg, pairs, structure, moves, support)
    for i2, j2 in zip(*pairs):
        i, j = i2 % M, j2 % N
        alt = again.pairs[i2][j2]
        if alt is not None and alt.cost < result.cost[i, j]:
            result.cost[i, j] = alt.cost
            result.pairs[i][j] = dataclasses.replace(alt, i=int(i), j=int(j), flipped=(bool(i2 >= M), bool(j2 >= N)))
    return result


def seated_start_pose(model: BodyModel, hip_rad: float, knee_rad: float) -> np.ndarray:
    """[P,3] axis-angles of a seated body: each knee (model.hinges) bent by `knee_rad`, its thigh swung forward by
    `hip_rad` about the same axis. The thigh's bone is found as the one pose bone besides the knee's own whose
    rotation moves the knee joint (the legs hang from the root), so any body model with knee hinges has it."""
    pose = np.zeros((model.num_pose, 3))
    knees = [h for h in model.hinges if h.name.endswith("knee")]
    if not knees:
        return pose
    P = model.num_pose
    params = model.zero_params(P + 1)
    trial = torch.zeros(P + 1, P, 3, dtype=params.pose.dtype)
    for k in knees:
        trial[torch.arange(P), torch.arange(P)] = torch.as_tensor(k.axis, dtype=trial.dtype) * 0.3
        params.pose = trial.clone()
        with torch.no_grad():
            joints = model.forward(params).joints.double().numpy()
        joint = skeleton.JOINT_INDEX[k.name]
        moved = np.linalg.norm(joints[:P, joint] - joints[P, joint], axis=-1)
        moved[k.pose_index] = 0.0
        axis = np.asarray(k.axis)
        pose[int(np.argmax(moved))] = -hip_rad * axis  # a positive angle swings a segment backwards (Hinge)
        pose[k.pose_index] = knee_rad * axis
    return pose


def seated_hips(kp: np.ndarray, cf: np.ndarray, shift: np.ndarray | float) -> np.ndarray:
    """The 2D keypoints [...,23,2] with each hip moved away from the shoulders by `shift` [...] x the 2D torso
    (shoulder midpoint to hip midpoint), where all four torso joints are seen (conf [...,23] > 0): where a detector
    puts the hips of a seated body (the thigh's crease, above the joint's centre) mapped onto the body model's."""
    axis = kp[..., list(skeleton.SHOULDERS), :].mean(-2) - kp[..., list(skeleton.HIPS), :].mean(-2)
    seen = (cf[..., list(skeleton.TORSO)] > 0).all(-1)
    out = kp.copy()
    out[..., list(skeleton.HIPS), :] -= np.where(seen[..., None], np.asarray(shift)[..., None] * axis, 0.0)[..., None, :]
    return out


def displacement_prior(moves_px: np.ndarray, transl: np.ndarray, cams: Sequence[Camera],
                       default_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian prior (mean [C,3], covariance [C,3,3], m) of each pair's shared displacement joints a - joints b
    (the person's move from frame a to frame b, negated). Each view whose detection's within-shot pelvis velocity is
    known tells the move across its ray: `moves_px` [C,2,2] (that velocity times the frames' time apart; nan: unknown) at
    the depth of the pair's root `transl` [C,2,3] (world), through the focal, with a deviation of `default_m` plus
    half its size; along the rays only the size prior: `default_m` plus the largest move seen. Neither known: mean 0,
    deviation `default_m` (a person standing still is triangulated as without the displacement)."""
    C = len(transl)
    info = np.zeros((C, 3, 3))
    pull = np.zeros((C, 3))
    largest = np.zeros(C)
    for v, cam in enumerate(cams):
        depth = np.abs(cam.to_camera(transl[:, v])[:, 2])
        move = moves_px[:, v] * depth[:, None] / np.array([cam.K[0, 0], cam.K[1, 1]])[None]  # [C,2] m
        known = np.isfinite(move).all(1)
        move = np.where(known[:, None], move, 0.0)
        size = np.linalg.norm(move, axis=1)
        sigma = default_m + 0.5 * size
        across = cam.R[:2]  # world -> the camera's x and y axes
        info += np.where(known, 1.0 / sigma**2, 0.0)[:, None, None] * (across.T @ across)[None]
        pull += np.where(known, 1.0 / sigma**2, 0.0)[:, None] * (move @ across)
        largest = np.maximum(largest, size)
    info += np.eye(3)[None] / ((default_m + largest) ** 2)[:, None, None]
    cov = np.linalg.inv(info)
    return -np.einsum("cij,cj->ci", cov, pull), cov


def capped_disagreement(joints: np.ndarray, mean: np.ndarray, cov: np.ndarray, cap_sigmas: float) -> np.ndarray:
    """[C] mean world distance between the two bodies' joints `joints` [C,2,23,3] after a shared displacement is
    taken off: their mean difference, moved towards the prior's `mean` [C,3] until within `cap_sigmas` of the prior
    (Mahalanobis, `cov` [C,3,3]), so a wrong person's disagreement beyond the expected move stays in the cost."""
    d = joints[:, 0] - joints[:, 1]
    off = d.mean(1) - mean
    dist = np.sqrt(np.einsum("ci,cij,cj->c", off, np.linalg.inv(cov), off))
    shift = mean + off * np.minimum(1.0, cap_sigmas / np.maximum(dist, 1e-12))[:, None]
    return np.linalg.norm(d - shift[:, None], axis=-1).mean(-1)


def _calibrated(model, cam_a, people_a, cam_b, people_b, cfg: MultiShotConfig,
                pairs: tuple[np.ndarray, np.ndarray] | None = None, structure: StructureTerm | None = None,
                moves: tuple[np.ndarray, np.ndarray] | None = None,
                support: SupportSurfaces | None = None) -> MultiShotResult:
    """Every candidate pair (or those in `pairs`: indices into people_a, people_b) fitted in one batch; with
    `cfg.seated_hypothesis` each pair twice, from the rest pose and from the seated one, the cheaper kept; with
    `structure` (and `structure_weight`) E_structure in a last stage; with `shape_min_joint_confidence` the shape
    from the confident joints, then the pose from all of them (`_shape_frozen`); with `moves` (each detection's
    image move [2] over the frames' time apart, px, nan: unknown) a shared displacement per pair (module docstring);
    with `support` the set judges each hypothesis' fitted joints (`scene_residual`) for the choice between them
    (`_collect`)."""
    M, N = len(people_a), len(people_b)
    ii, jj, kp, cf, sc = _pairs_arrays(people_a, people_b, pairs)
    cf_all = cf
    if cfg.shape_min_joint_confidence:  # the shape's evidence: the joints at the layout's confidence or more
        least = _per_layout(cfg.shape_min_joint_confidence, people_a, people_b, ii, jj)
        cf = np.where(cf >= least[..., None], cf, 0.0)
    C = len(ii)
    P = np.stack([cam_a.P, cam_b.P])
    inits = [np.zeros((model.num_pose, 3))]
    if cfg.seated_hypothesis:
        inits.append(seated_start_pose(model, cfg.seated_hip_rad, cfg.seated_knee_rad))
    H = len(inits)
    # each start's root and height: the triangulated joints against the rest body, or (seated_own_start) the seated one
    aligned = [None] + [p if cfg.seated_own_start else None for p in inits[1:]]
    orient = np.zeros((H, C, 2, 3, 3))
    transl = np.zeros((H, C, 2, 3))
    heights = np.zeros((H, C))
    common = ((cf_all[:, 0] > 0) & (cf_all[:, 1] > 0)).sum(-1)
    for c in range(C):
        w = cf[c, 0] * cf[c, 1]
        pts = triangulate_dlt(np.broadcast_to(P, (skeleton.NUM_JOINTS, 2, 3, 4)), kp[c].transpose(1, 0, 2), cf[c].T)
        in_front = (cam_a.to_camera(np.nan_to_num(pts))[:, 2] > 0) & (cam_b.to_camera(np.nan_to_num(pts))[:, 2] > 0)
        for h, start in enumerate(aligned):
            if h > 0 and start is None:  # the rest body's alignment
                orient[h, c], transl[h, c], heights[h, c] = orient[0, c], transl[0, c], heights[0, c]
                continue
            init = init_from_points(model, np.where(in_front[:, None], pts, np.nan), w, pose=start)
            if init is None:
                o, t = monocular_hypotheses(model, cam_a, kp[c, 0], cf[c, 0], n_yaw=cfg.n_yaw)
                k = _quick_pick(model, [cam_a, cam_b], kp[c], cf[c], sc[c], o, t)
                init = RootInit(o[k], t[k], cfg.fit.prior.height_mean_m)
            orient[h, c] = init.orient
            transl[h, c] = init.transl
            heights[h, c] = init.height
    shape = model.shape_for_height(heights.reshape(-1)).reshape(H * C, 1, -1)
    prior = None if moves is None else displacement_prior(
        np.stack([moves[0][ii], moves[1][jj]], 1), transl[0], [cam_a, cam_b], cfg.glob_displacement_default_m)
    shared = cfg.calibrated_bodies == "shared"
    layout = ONE_BODY_TWO_VIEWS if shared else PAIR_GLOB
    orient, transl = orient.reshape(H * C, 2, 3, 3), transl.reshape(H * C, 2, 3)
    roots = (orient[:, :1], transl[:, :1]) if shared else (orient, transl)
    pose = np.concatenate([np.broadcast_to(p, (C, layout.n_poses, *p.shape)) for p in inits])
    rep = lambda a: np.concatenate([a] * H)
    shift = _per_layout(cfg.seated_hip_shift, people_a, people_b, ii, jj)
    kps = [kp] if H == 1 else [kp, seated_hips(kp, cf_all, shift)]  # the seated fit's hips
    term = structure if cfg.use_structure and cfg.structure_weight > 0 else None
    fit_cfg = cfg.fit if term is None else cfg.fit.refined_with_structure(cfg.structure_weight, cfg.structure_iters)
    prob = Problem.build(layout, [[cam_a, cam_b]] * (H * C), np.concatenate(kps), rep(cf), rep(sc), *roots,
                         shape, model.num_pose, pose=pose, dtype=model.dtype,
                         pose_mean=pose if cfg.seated_prior else None, structure=term,
                         glob_move=None if prior is None else (rep(prior[0])[:, None], rep(prior[1])[:, None]))
    res = fit(model, prob, fit_cfg, cap=cfg.reproj_cap)
    if cfg.shape_min_joint_confidence:  # by the option, not by the batch: a mirrored refit's costs stay comparable
        res = _shape_frozen(model, prob, res, rep(cf_all), fit_cfg, cfg.reproj_cap)
    if shared:
        agreement = np.zeros(H * C)
    elif prior is None:
        agreement = res.glob_m[:, 0].numpy()
    else:
        agreement = capped_disagreement(res.joints.double().numpy(), *map(rep, prior), cfg.glob_displacement_cap_sigmas)
    seated = np.repeat(np.arange(H) == 1, C)
    scene = None
    if support is not None and H > 1 and cfg.seated_scene_band is not None:
        scene = scene_residual(support, res.joints.double().numpy(), seated, sole_clearance(model), seat_clearance(model))
    return _collect(res, np.tile(ii, H), np.tile(jj, H), M, N, agreement, np.tile(common, H), cfg, "world",
                    seated=seated, scene=scene)


def scene_residual(support: SupportSurfaces, joints: np.ndarray, seated: np.ndarray, sole: float,
                   seat: float) -> np.ndarray:
    """[C] how far each fit (joints [C,nb,23,3], world) is from resting on the set as its start (`seated` [C]) has
    it, m, the worse of its bodies: a standing fit's lowest joint from `sole` above the floor; a seated fit's the same
    (a sitter's feet rest on the floor too) or, where a seat lies under its hips (a raised top at seat height:
    `SupportSurfaces.seat_under`), its hips from `seat` above that seat, the nearer. The set's grid may miss a seat
    its sitter hid: the generated episodes' quick NeRF has no sofa at all, only the floor."""
    hips = joints[..., list(skeleton.HIPS), :].mean(-2)  # [C,nb,3]
    low = (joints @ support.up).min(-1)  # [C,nb]
    on_floor = np.abs(low - support.floor - sole)
    on_seat = np.where(support.seat_under(hips), np.abs(support.gap(hips) - seat), np.inf)
    return np.where(seated[:, None], np.minimum(on_floor, on_seat), on_floor).max(-1)


def _shape_frozen(model: BodyModel, prob: Problem, res: FitResult, conf: np.ndarray, fit_cfg: FitConfig,
                  cap: float) -> FitResult:
    """`res` (the fit of `prob`) fitted again to the confidences `conf` [C,O,23] in one last stage, `fit_cfg`'s last
    without "shape": root and pose from all the joints, the shape as `res` has it."""
    L, C = prob.layout, prob.n_components
    nb = L.n_bodies
    assert L.root_of == L.pose_of == tuple(range(nb)) and L.n_shapes == 1, "one root and pose per body, one shape"
    p = res.params
    again = dataclasses.replace(
        prob, conf=torch.as_tensor(conf, dtype=prob.conf.dtype),
        orient=rotvec_to_rotmat(p.orient).reshape(C, nb, 3, 3).to(prob.orient.dtype),
        transl=p.transl.reshape(C, nb, 3).to(prob.transl.dtype), pose=p.pose.reshape(C, nb, *p.pose.shape[1:]).to(prob.pose.dtype),
        shape=p.shape.reshape(C, nb, -1)[:, :1].to(prob.shape.dtype), shape_fixed=True)
    last = fit_cfg.stages[-1]
    return fit(model, again, fit_cfg.model_copy(update={"stages": (last.model_copy(update={"free": ("root", "pose")}),)}), cap=cap)


def _best_single_roots(model, cams: Sequence[Camera], people: Sequence[PersonKeypoints], cfg: MultiShotConfig):
    ks, cs, ss = stack(people)
    shape = model.default_shape(len(people)).reshape(len(people), 1, -1)
    return best_heading(*heading_candidates(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters))


def _partial(model, cam_a, people_a, cam_b, people_b, cfg: MultiShotConfig) -> MultiShotResult:
    M, N = len(people_a), len(people_b)
    o_a, t_a = _best_single_roots(model, [cam_a] * M, people_a, cfg)
    o_b, t_b = _best_single_roots(model, [cam_b] * N, people_b, cfg)
    ii, jj, kp, cf, sc = _pairs_arrays(people_a, people_b)
    C = len(ii)
    orient = np.stack([o_a[ii], o_b[jj]], 1)
    transl = np.stack([t_a[ii], t_b[jj]], 1)
    common = ((cf[:, 0] > 0) & (cf[:, 1] > 0)).sum(-1)
    prob = Problem.build(
        PAIR_SHARED_POSE, [[cam_a, cam_b]] * C, kp, cf, sc, orient, transl,
        model.default_shape(C).reshape(C, 1, -1), model.num_pose, dtype=model.dtype,
    )
    res = fit(model, prob, cfg.fit, cap=cfg.reproj_cap)
    return _collect(res, ii, jj, M, N, np.zeros(C), common, cfg, "camera")


def _uncalibrated(model, cam_a, people_a, cam_b, people_b, cfg: MultiShotConfig) -> MultiShotResult:
    M, N = len(people_a), len(people_b)
    cams = [cam_a] * M + [cam_b] * N
    people = list(people_a) + list(people_b)
    o, t = _best_single_roots(model, cams, people, cfg)
    ks, cs, ss = stack(people)
    n = M + N
    prob = Problem.build(
        SINGLE, [[c] for c in cams], ks[:, None], cs[:, None], ss[:, None], o[:, None], t[:, None],
        model.default_shape(n).reshape(n, 1, -1), model.num_pose, dtype=model.dtype,
    )
    single = fit(model, prob, cfg.fit, cap=cfg.reproj_cap)
    ii, jj, _, cf, _ = _pairs_arrays(people_a, people_b)
    C = len(ii)
    common = ((cf[:, 0] > 0) & (cf[:, 1] > 0)).sum(-1)
    joints = single.joints[:, 0].double().numpy()
    agreement = np.zeros(C)
    aligned_b = np.zeros((C, skeleton.NUM_JOINTS, 3))
    for c, (i, j) in enumerate(zip(ii, jj)):
        ja, jb = joints[i], joints[M + j]
        wgt = np.minimum(cf[c, 0], cf[c, 1]) + 1e-3
        aligned_b[c] = umeyama(jb, ja, wgt).apply(jb)
        agreement[c] = float(np.linalg.norm(aligned_b[c] - ja, axis=-1).mean())
    costs = np.full((M, N), np.inf)
    pairs: list[list[PairFit | None]] = [[None] * N for _ in range(M)]
    for c, (i, j) in enumerate(zip(ii, jj)):
        ra, rb = float(single.reproj_norm[i, 0]), float(single.reproj_norm[M + j, 0])
        height = float(single.height[i, 0])
        cost = 0.5 * (ra + rb) + cfg.glob_cost_weight * agreement[c] / max(height, 1e-3)
        if common[c] < cfg.min_common_joints:
            cost = np.inf
        costs[i, j] = cost
        pairs[i][j] = PairFit(
            int(i), int(j), float(cost), (ra, rb),
            (float(single.reproj_px[i, 0]), float(single.reproj_px[M + j, 0])), float(agreement[c]), height,
            single.params.index([i]), single.params.index([M + j]), joints[i], joints[M + j], "camera",
        )
    return MultiShotResult("uncalibrated", costs, pairs, 0.0)


def _collect(res: FitResult, ii, jj, M, N, agreement, common, cfg: MultiShotConfig, frame,
             seated: np.ndarray | None = None, scene: np.ndarray | None = None) -> MultiShotResult:
    """The pairs' fits as a cost matrix; a pair fitted more than once (from the rest pose first, then from the
    seated one: `seated`) keeps its cheapest fit, the seated one only where it is `cfg.seated_margin` cheaper; where
    their costs are within `cfg.seated_scene_band` of the cheaper, the one resting on the set (`scene` [C], m:
    `scene_residual`) by `cfg.seated_scene_min_gap_m` more than the other."""
    costs = np.full((M, N), np.inf)
    resting = np.full((M, N), np.inf)
    pairs: list[list[PairFit | None]] = [[None] * N for _ in range(M)]
    joints = res.joints.double().numpy()
    nb = joints.shape[1]
    second = 1 if nb > 1 else 0  # one shared body: both views' body is the same
    for c, (i, j) in enumerate(zip(ii, jj)):
        ra, rb = float(res.reproj_norm[c, 0]), float(res.reproj_norm[c, 1])
        height = float(res.height[c, 0])
        cost = 0.5 * (ra + rb) + cfg.glob_cost_weight * float(agreement[c]) / max(height, 1e-3)
        if common[c] < cfg.min_common_joints or not np.isfinite(cost):
            cost = np.inf
        margin = cfg.seated_margin if seated is not None and seated[c] else 0.0
        if pairs[i][j] is not None and not _keeps_second(
                cost, costs[i, j], margin, cfg.seated_scene_band, cfg.seated_scene_min_gap_m,
                None if scene is None else (float(resting[i, j]), float(scene[c]))):
            continue
        costs[i, j] = cost
        resting[i, j] = np.inf if scene is None else scene[c]
        pairs[i][j] = PairFit(
            int(i), int(j), float(cost), (ra, rb), (float(res.reproj_px[c, 0]), float(res.reproj_px[c, 1])),
            float(agreement[c]), height, res.params.index([nb * c]), res.params.index([nb * c + second]),
            joints[c, 0], joints[c, second], frame, seated=bool(seated is not None and seated[c]),
        )
    return MultiShotResult(cfg.mode, costs, pairs, 0.0)


def _keeps_second(cost: float, first: float, margin: float, band: float | None, min_gap_m: float,
                  scene: tuple[float, float] | None) -> bool:
    """Whether a pair's second fit (cost `cost`) replaces its first (`first`): where the costs are within `band` of
    the cheaper and one fit rests on the set by `min_gap_m` more than the other (`scene`: the first's and the second's
    `scene_residual`, m), that one; else the second where it is `margin` cheaper."""
    tie = scene is not None and band is not None and np.isfinite([cost, first, *scene]).all() \
        and abs(cost - first) <= band * min(cost, first) and abs(scene[0] - scene[1]) >= min_gap_m
    if tie:
        return scene[1] < scene[0]
    return cost < (1.0 - margin) * first
