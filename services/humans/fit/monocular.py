"""Contextual monocular fitting: every frame that is not a shot change, batched over person-frames.

Context, each piece switchable for the paper's ablations:
* camera: the frame's calibrated camera (K and pose, fixed) puts the body in the world; without it a
  heuristic focal (focal_factor * max(w, h)) and the camera frame are used;
* shape: the track's shape from its nearest shot change, fixed; without it shape is free (priors only);
* structure: E_structure from the NeRF density grid keeps the body out of furniture (needs the camera).

`ablation("no_context")` turns all three off.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal, Sequence

import numpy as np
import torch

from services.humans.fit.init import best_heading, heading_candidates
from services.humans.fit.config import FitStage, MonocularConfig
from services.humans.fit.problem import SINGLE, Problem
from services.humans.fit.solvers import fit
from services.humans.body.interface import BodyModel, BodyParams
from services.humans.body.so3 import rotmat_to_rotvec, rotvec_to_rotmat
from services.humans.cameras import Camera
from shared.contracts.keypoints import PersonKeypoints
from services.humans.keypoints.io import stack
from services.humans.fit.structure import StructureTerm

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


def fit_monocular(
    model: BodyModel,
    cameras: Sequence[Camera],
    people: Sequence[PersonKeypoints],
    shapes: torch.Tensor | None = None,
    config: MonocularConfig | None = None,
    structure: StructureTerm | None = None,
    init: BodyParams | None = None,
) -> MonocularFit:
    """Fit N person-frames at once: cameras[n] sees people[n]; shapes [N,S] fixes each body's shape
    (required unless use_shape is off); `init` (e.g. the previous frame's fit, same frame of
    reference) replaces the heading search."""
    cfg = config or MonocularConfig()
    t0 = time.perf_counter()
    n = len(people)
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
    if init is not None:
        orient = rotvec_to_rotmat(init.orient.to(model.dtype)).double().numpy()
        transl = init.transl.double().numpy()
        pose = init.pose.double().numpy()[:, None]
    elif cfg.full_fit_headings > 1:
        return _fit_best_headings(model, cameras, people, shapes, shape, cfg, structure, cams, t0)
    else:
        orient, transl = best_heading(*heading_candidates(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters))
        pose = None
    term = structure if (cfg.use_structure and cfg.use_camera and structure is not None) else None
    fit_cfg = cfg.fit
    if term is not None:
        stages = tuple(st.model_copy(update={"structure": False}) for st in fit_cfg.stages) + (FitStage(iters=cfg.structure_iters),)
        fit_cfg = fit_cfg.model_copy(update={
            "weights": fit_cfg.weights.model_copy(update={"structure": cfg.structure_weight}), "stages": stages,
        })
    prob = Problem.build(
        SINGLE, [[c] for c in cams], ks[:, None], cs[:, None], ss[:, None], orient[:, None], transl[:, None],
        shape, model.num_pose, pose=pose, dtype=model.dtype, shape_fixed=shape_fixed, structure=term,
    )
    res = fit(model, prob, fit_cfg)
    inside = None if res.structure_inside is None else res.structure_inside[:, 0].numpy()
    return MonocularFit(
        res.params, res.joints[:, 0].double().numpy(), res.reproj_px[:, 0].numpy(), res.reproj_norm[:, 0].numpy(),
        res.height[:, 0].numpy(), "world" if cfg.use_camera else "camera", inside, time.perf_counter() - t0,
        res.energy.numpy(),
    )


def _fit_best_headings(model, cameras, people, shapes, shape, cfg: MonocularConfig, structure, cams, t0: float) -> MonocularFit:
    """The `full_fit_headings` best root-only headings of each person-frame, fully fitted in one batch;
    the lowest final energy wins."""
    n = len(people)
    ks, cs, ss = stack(people)
    o_all, t_all, e_all = heading_candidates(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters)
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
    fits = fit_monocular(model, repeat(cameras), repeat(people), None if shapes is None else shapes.repeat_interleave(k, 0),
                         single, structure, init)
    assert fits.energy is not None
    best = np.arange(n) * k + fits.energy.reshape(n, k).argmin(1)
    return _select(fits, best, time.perf_counter() - t0)


def _select(fit: MonocularFit, idx: np.ndarray, seconds: float) -> MonocularFit:
    """The person-frames `idx` of a fit."""
    opt = lambda a: None if a is None else a[idx]  # noqa: E731
    return MonocularFit(fit.params.index(torch.as_tensor(idx)), fit.joints[idx], fit.reproj_px[idx], fit.reproj_norm[idx],
                        fit.height_m[idx], fit.frame, opt(fit.structure_inside), seconds, opt(fit.energy))
