"""Contextual monocular fitting: every frame that is not a shot change, batched over person-frames.

Context, each piece switchable for the paper's ablations:
* camera: the frame's calibrated camera (K and pose, fixed) puts the body in the world; without it a
  heuristic focal (focal_factor * max(w, h)) and the camera frame are used;
* shape: the track's shape from its nearest shot change, fixed; without it shape is free (priors only);
* structure: E_structure from the NeRF density grid keeps the body out of furniture (needs the camera);
* support: the floor and furniture tops (support.py) hold the feet that are seen, as a term and as the
  initial depth (needs the camera); a sitter with no foot held rests its hips on a seat (`_seated_refit`),
  one the grid found or one a multi-shot sitter marked (support.with_seats);
* left/right: the mirrored labelling is fitted too where the facing is ambiguous or the fit is poor (with
  `flip_keep_mirror` off only as a second start, turned round, for the labels as they are).

`ablation("no_context")` turns the first four off.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Literal, Sequence

import numpy as np
import torch

from services.humans.fit.init import (HIPS, best_heading, contact_flags, heading_candidates, is_seated, rigidly_moved,
                                      seat_clearance, sole_clearance)
from services.humans.fit.labelling import face_seen, mirror, side_view
from services.humans.fit.config import MonocularConfig
from services.humans.fit.problem import SINGLE, Problem
from services.humans.fit.solvers import fit
from services.humans.body.interface import BodyModel, BodyParams
from services.humans.body.so3 import rotmat_to_rotvec, rotvec_to_rotmat
from services.humans.cameras import Camera
from services.humans.skeleton import SHOULDERS
from shared.contracts.keypoints import PersonKeypoints
from services.humans.keypoints.io import stack
from services.humans.fit.structure import StructureTerm
from services.humans.fit.support import SupportSurfaces

@dataclasses.dataclass
class MonocularFit:
    params: BodyParams  # [N]
    joints: np.ndarray  # [N,23,3] in `frame`
    reproj_px: np.ndarray  # [N]
    reproj_norm: np.ndarray  # [N]
    height_m: np.ndarray  # [N]
    frame: Literal["world", "camera"]
    structure_inside: np.ndarray | None  # [N] structure-subset vertices inside matter
    seconds: float
    energy: np.ndarray | None = None  # [N] final fitting energy (comparable between fits of one problem)
    support_gap_m: np.ndarray | None = None  # [N] lowest joint's height above its support surface
    flipped: np.ndarray | None = None  # [N] the 2D labelling was fitted mirrored (left <-> right)


@dataclasses.dataclass
class _Clearances:
    """The body model's sole and seat clearances (a forward pass each), computed once per fit_monocular call and
    only where needed."""

    model: BodyModel

    @functools.cached_property
    def sole(self) -> float:
        return sole_clearance(self.model)

    @functools.cached_property
    def seat(self) -> float:
        return seat_clearance(self.model)


def fit_monocular(
    model: BodyModel,
    cameras: Sequence[Camera],
    people: Sequence[PersonKeypoints],
    shapes: torch.Tensor | None = None,
    config: MonocularConfig | None = None,
    structure: StructureTerm | None = None,
    init: BodyParams | None = None,
    support: SupportSurfaces | None = None,
) -> MonocularFit:
    """Fit N person-frames at once: cameras[n] sees people[n]; shapes [N,S] fixes each body's shape
    (required unless use_shape is off); `init` (e.g. the previous frame's fit, same frame of
    reference) replaces the heading search; `support` (world) holds the seen feet. Where the config
    says so, the mirrored labelling is fitted too and kept where it reprojects clearly better (`flipped`), or
    (`flip_keep_mirror` off) only used, turned round, as a second start for the labels as they are."""
    cfg = config or MonocularConfig()
    clear = _Clearances(model)
    first = _fit_labelling(model, cameras, people, shapes, cfg, structure, init, support, clear)
    if cfg.flip == "off" or not len(people) or not (cfg.flip_keep_mirror or cfg.flip_turned_check):
        return first
    # Without the face, the mirrored labelling is the same body turned round: as good a fit, no evidence.
    todo = np.flatnonzero([face_seen(p) and (cfg.flip == "all" or side_view(p, cfg.flip_facing_ratio) or float(c) > cfg.flip_cost)
                           for p, c in zip(people, first.reproj_norm)])
    if not len(todo):
        return first
    mirrored = [mirror(people[i]) for i in todo]
    second = _fit_labelling(model, [cameras[i] for i in todo], mirrored, None if shapes is None else shapes[todo], cfg,
                            structure, None if init is None else init.index(torch.as_tensor(todo)), support, clear)
    pick = np.arange(len(people))
    # By the data term alone, by a margin: the total energy also holds the pose prior, which can favour
    # the mirrored body turned round over a true but bent pose (synthetic stage scene: 1.9 px vs 1.5 px).
    better = second.reproj_norm < (1.0 - cfg.flip_margin) * first.reproj_norm[todo]
    second.flipped = np.ones(len(todo), bool)
    merged, seconds = _concat(first, second), first.seconds + second.seconds
    won = todo[better]
    if len(won) and cfg.flip_turned_check:
        # The mirrored labelling wins where the labels are swapped, but also where the first fit missed its facing
        # (a heading search on the rest pose): then the labels as they are, fitted from the mirrored fit's facing
        # turned round, fit as well. Keep the mirror only where it still wins by the margin.
        vertical = support.up if (support is not None and cfg.use_camera) else None
        starts = BodyParams.cat([_turned_round(model, second.params.index([k]), second.joints[k], vertical)
                                 for k in np.flatnonzero(better)])
        third = _fit_labelling(model, [cameras[i] for i in won], [people[i] for i in won],
                               None if shapes is None else shapes[won], cfg, structure, starts, support, clear)
        as_is = np.minimum(first.reproj_norm[won], third.reproj_norm)
        still = second.reproj_norm[better] < (1.0 - cfg.flip_margin) * as_is
        still &= cfg.flip_keep_mirror
        regained = ~still & (third.reproj_norm < first.reproj_norm[won])
        pick[won[still]] = len(people) + np.flatnonzero(better)[still]
        pick[won[regained]] = len(people) + len(todo) + np.flatnonzero(regained)
        return _select(_concat(merged, third), pick, seconds + third.seconds)
    pick[won] = len(people) + np.flatnonzero(better)
    return _select(merged, pick, seconds)


def _turned_round(model: BodyModel, params: BodyParams, joints: np.ndarray, vertical: np.ndarray | None) -> BodyParams:
    """One fitted body (batch 1, joints [23,3]) turned 180 deg about the vertical through its hips: gravity's up
    where the world has one (`vertical`), else the body's own spine (hips to shoulders). Not the camera's image up:
    on a camera pitched by t that axis leans t from the vertical, and the turned body would lean 2t."""
    pivot = joints[list(HIPS)].mean(0)
    up = vertical if vertical is not None else joints[list(SHOULDERS)].mean(0) - pivot
    up = np.asarray(up, float) / np.linalg.norm(up)
    R = 2.0 * np.outer(up, up) - np.eye(3)
    return rigidly_moved(model, params, R, pivot - R @ pivot)


def _fit_labelling(
    model: BodyModel,
    cameras: Sequence[Camera],
    people: Sequence[PersonKeypoints],
    shapes: torch.Tensor | None,
    cfg: MonocularConfig,
    structure: StructureTerm | None,
    init: BodyParams | None,
    support: SupportSurfaces | None,
    clear: _Clearances,
    sit: bool = False,
) -> MonocularFit:
    """One batched monocular fit of the detections as they are labelled. With the shape free, the bodies
    the support holds by their seen feet are fitted apart with `support_height_weight`: the floor
    measures their scale, so the height prior need not carry it. `sit`: every body is held by its hips on
    the seat below them (`_seated_refit`)."""
    n = len(people)
    if (n and support is not None and cfg.use_support and cfg.use_camera and not cfg.use_shape
            and cfg.support_height_weight is not None):
        ks, cs, _ = stack(people)
        held = contact_flags(model, cameras, ks, cs, support, clear.sole) > 0
        groups = [np.flatnonzero(held), np.flatnonzero(~held)]
        held_cfg = cfg.model_copy(update={"free_shape_height_weight": cfg.support_height_weight, "support_height_weight": None})
        other_cfg = cfg.model_copy(update={"support_height_weight": None})
        fits, order = [], []
        for idx, c in zip(groups, (held_cfg, other_cfg)):
            if len(idx):
                fits.append(_fit_labelling(model, [cameras[i] for i in idx], [people[i] for i in idx], None, c, structure,
                                           None if init is None else init.index(torch.as_tensor(idx)), support, clear))
                order.append(idx)
        if len(fits) == 1:
            return fits[0]
        pos = np.empty(n, int)
        pos[np.concatenate(order)] = np.arange(n)
        return _select(_concat(fits[0], fits[1]), pos, fits[0].seconds + fits[1].seconds)
    t0 = time.perf_counter()
    if len(cameras) != n:
        raise ValueError(f"{len(cameras)} cameras for {n} people")
    if n == 0:
        empty = np.zeros((0,))
        return MonocularFit(model.zero_params(0), np.zeros((0, 23, 3)), empty, empty, empty, "world", None, 0.0)
    cams = [c if cfg.use_camera else Camera.heuristic(c.width, c.height, cfg.focal_factor, c.name) for c in cameras]
    shape_fixed = cfg.use_shape
    if shape_fixed:
        if shapes is None:
            raise ValueError("fit_monocular needs the track shapes when use_shape is on")
        shape = shapes.to(model.dtype).reshape(n, 1, -1)
    else:
        shape = model.default_shape(n).reshape(n, 1, -1)
    ks, cs, ss = stack(people)
    if not shape_fixed and cfg.use_camera and cfg.free_shape_height_weight is not None:
        w = cfg.fit.weights.model_copy(update={"height": cfg.free_shape_height_weight})
        cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"weights": w}), "free_shape_height_weight": None})
    floor = support if (cfg.use_support and cfg.use_camera) else None
    clearance = 0.0 if floor is None else clear.sole
    contact = None if floor is None else contact_flags(model, cams, ks, cs, floor, clearance, shape[:, 0])
    if sit and contact is not None:
        contact = np.ones(n)
    if floor is not None:
        w = cfg.fit.weights.model_copy(update={"support": cfg.support_weight})
        cfg = cfg.model_copy(update={"fit": cfg.fit.model_copy(update={"weights": w})})
    if init is not None:
        orient = rotvec_to_rotmat(init.orient.to(model.dtype)).double().numpy()
        transl = init.transl.double().numpy()
        pose = init.pose.double().numpy()[:, None]
    elif cfg.full_fit_headings > 1:
        return _fit_best_headings(model, cameras, people, shapes, shape, cfg, structure, cams, t0, floor, clearance,
                                  clear)
    else:
        orient, transl = best_heading(*heading_candidates(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters,
                                                          floor, contact, clearance))
        pose = None
    term = structure if (cfg.use_structure and cfg.use_camera and structure is not None) else None
    fit_cfg = cfg.fit if term is None else cfg.fit.refined_with_structure(cfg.structure_weight, cfg.structure_iters)
    prob = Problem.build(
        SINGLE, [[c] for c in cams], ks[:, None], cs[:, None], ss[:, None], orient[:, None], transl[:, None],
        shape, model.num_pose, pose=pose, dtype=model.dtype, shape_fixed=shape_fixed, structure=term,
        support=floor, contact=None if contact is None else contact[:, None], clearance=clearance,
        seated=np.ones((n, 1)) if sit else None, seat_clearance=clear.seat if sit else 0.0,
    )
    res = fit(model, prob, fit_cfg)
    inside = None if res.structure_inside is None else res.structure_inside[:, 0].numpy()
    joints = res.joints[:, 0].double().numpy()
    gap = None
    if support is not None and cfg.use_camera:
        gap = support.gap(joints).min(1)
    out = MonocularFit(
        res.params, joints, res.reproj_px[:, 0].numpy(), res.reproj_norm[:, 0].numpy(),
        res.height[:, 0].numpy(), "world" if cfg.use_camera else "camera", inside, time.perf_counter() - t0,
        res.energy.numpy(), gap, np.zeros(n, bool),
    )
    if floor is None or sit or not cfg.seat:
        return out
    assert contact is not None
    return _seated_refit(model, cams, people, shapes, cfg, structure, floor, out, contact, clear)


def _seated_refit(model: BodyModel, cams: Sequence[Camera], people: Sequence[PersonKeypoints], shapes: torch.Tensor | None,
                  cfg: MonocularConfig, structure: StructureTerm | None, support: SupportSurfaces, first: MonocularFit,
                  contact: np.ndarray, clear: _Clearances) -> MonocularFit:
    """Sitters whose feet the floor cannot hold (none seen, or hidden by the set): where the fit sits (`is_seated`)
    and its hips' ray meets a seat (`SupportSurfaces.seat_point`), fitted again from there with the hips held on
    the seat; kept unless the 2D fits `seat_max_reproj_ratio` times worse."""
    ks, cs, _ = stack(people)
    clearance = clear.seat
    hips_seen = (cs[:, list(HIPS)] > 0).all(1)
    todo, shift = [], []
    for i in np.flatnonzero((contact == 0) & hips_seen & is_seated(first.joints, support.up)):
        cam = cams[i]
        mid = ks[i, list(HIPS)].mean(0)
        ray = cam.R.T @ np.linalg.solve(cam.K, np.array([mid[0], mid[1], 1.0]))
        seat = support.seat_point(cam.center, ray, clearance, cfg.seat_heights_m)
        if seat is not None:
            todo.append(i)
            shift.append(seat - first.joints[i, list(HIPS)].mean(0))
    if not todo:
        return first
    idx = np.array(todo)
    p = first.params.index(torch.as_tensor(idx))
    moved = BodyParams(p.pose, p.orient, p.transl + torch.as_tensor(np.array(shift), dtype=p.transl.dtype), p.shape)
    sat = _fit_labelling(model, [cams[i] for i in idx], [people[i] for i in idx], None if shapes is None else shapes[idx],
                         cfg, structure, moved, support, clear, sit=True)
    keep = sat.reproj_norm <= cfg.seat_max_reproj_ratio * first.reproj_norm[idx]
    pick = np.arange(len(people))
    pick[idx[keep]] = len(people) + np.flatnonzero(keep)
    return _select(_concat(first, sat), pick, first.seconds + sat.seconds)


def _fit_best_headings(model, cameras, people, shapes, shape, cfg: MonocularConfig, structure, cams, t0: float,
                       support: SupportSurfaces | None, clearance: float, clear: _Clearances) -> MonocularFit:
    """The `full_fit_headings` best root-only headings of each person-frame, fully fitted in one batch;
    the lowest final energy wins."""
    n = len(people)
    ks, cs, ss = stack(people)
    contact = None if support is None else contact_flags(model, cams, ks, cs, support, clearance, shape[:, 0])
    o_all, t_all, e_all = heading_candidates(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters,
                                             support, contact, clearance)
    k = min(cfg.full_fit_headings, cfg.n_yaw)
    top = np.argsort(e_all, 1)[:, :k]  # [n,k]
    rows = np.arange(n)[:, None]
    init = BodyParams(
        torch.zeros(n * k, model.num_pose, 3, dtype=model.dtype),
        rotmat_to_rotvec(torch.as_tensor(o_all[rows, top].reshape(n * k, 3, 3), dtype=model.dtype)),
        torch.as_tensor(t_all[rows, top].reshape(n * k, 3), dtype=model.dtype), shape[:, 0].repeat_interleave(k, 0),
    )
    repeat = lambda items: [x for x in items for _ in range(k)]  # noqa: E731
    single = cfg.model_copy(update={"full_fit_headings": 1})
    fits = _fit_labelling(model, repeat(cameras), repeat(people), None if shapes is None else shapes.repeat_interleave(k, 0),
                          single, structure, init, support, clear)
    assert fits.energy is not None
    best = np.arange(n) * k + fits.energy.reshape(n, k).argmin(1)
    return _select(fits, best, time.perf_counter() - t0)


def _select(fit: MonocularFit, idx: np.ndarray, seconds: float) -> MonocularFit:
    """The person-frames `idx` of a fit."""
    opt = lambda a: None if a is None else a[idx]  # noqa: E731
    return MonocularFit(fit.params.index(torch.as_tensor(idx)), fit.joints[idx], fit.reproj_px[idx], fit.reproj_norm[idx],
                        fit.height_m[idx], fit.frame, opt(fit.structure_inside), seconds, opt(fit.energy),
                        opt(fit.support_gap_m), opt(fit.flipped))


def _concat(a: MonocularFit, b: MonocularFit) -> MonocularFit:
    """The person-frames of `a`, then those of `b`."""
    cat = lambda x, y: None if x is None or y is None else np.concatenate([x, y])  # noqa: E731
    return MonocularFit(BodyParams.cat([a.params, b.params]), cat(a.joints, b.joints), cat(a.reproj_px, b.reproj_px),
                        cat(a.reproj_norm, b.reproj_norm), cat(a.height_m, b.height_m), a.frame,
                        cat(a.structure_inside, b.structure_inside), a.seconds + b.seconds, cat(a.energy, b.energy),
                        cat(a.support_gap_m, b.support_gap_m), cat(a.flipped, b.flipped))
