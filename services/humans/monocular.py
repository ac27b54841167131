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
from pydantic import BaseModel, Field

from services.humans import fitting
from services.humans.body_model import BodyModel, BodyParams, rotmat_to_rotvec, rotvec_to_rotmat
from services.humans.cameras import Camera
from services.humans.keypoints_io import PersonKeypoints, stack
from services.humans.structure import StructureTerm

Ablation = Literal["full", "no_camera", "no_shape", "no_structure", "no_context"]


def _default_fit() -> fitting.FitConfig:
    # One view constrains depth only through body size and foreshortening: a stronger pose prior and
    # a tighter robust scale than multi-shot fitting (tuned on pose2sim_lab: MPJPE 182 -> 123 mm).
    weights = fitting.FitWeights(pose_l2=0.5, reproj_gm_sigma=0.05, limits=20.0)
    return fitting.FitConfig(stages=(fitting.FitStage(iters=5, free=("root",)), fitting.FitStage(iters=20)), weights=weights)


class MonocularConfig(BaseModel):
    use_camera: bool = True
    use_shape: bool = True
    use_structure: bool = True
    fit: fitting.FitConfig = Field(default_factory=_default_fit)
    structure_weight: float = Field(5.0, ge=0.0)
    # E_structure refines a fit made without it: switched on from the start, it can trap the first
    # (root-only) iterations in a worse minimum (seen on pose2sim: feet grazing the blurred floor).
    structure_iters: int = Field(10, ge=1)
    focal_factor: float = Field(1.0, gt=0.0)
    # Shape free (no shot-change shape) with the calibrated camera: scale and depth are exactly
    # ambiguous in one view, so the height prior must carry the scale. At the fit's own height weight
    # (0.01) the sliders' proportion cues set it instead (H36M gt2d: heights 1.64, depth errors -0.19
    # and -0.62 m); at 1.0 a 1-std height costs what a 1 % reprojection error does (H36M gt2d MPJPE
    # S1 215 -> 96, S7 181 -> 82, S8 685 -> 550 mm; pose2sim no_shape cross-shot PCK 77.9 -> 92.1 %).
    # Not applied without the camera: there the focal is a guess (focal_factor), and a held height
    # turns its error straight into depth (pose2sim no_context PCK 43 -> 23 %). None: the fit's weight.
    free_shape_height_weight: float | None = Field(1.0, ge=0.0)
    n_yaw: int = Field(8, ge=1)  # headings tried; 8 rather than 4 fixed a back-to-front fit on H36M S1
    hypothesis_iters: int = Field(5, ge=1)
    # Headings (best root-only energies first) carried through the full fit; the lowest final energy
    # wins. The root-only ranking is made with the rest pose, which misranks bent poses (sitting).
    # Off by default: on H36M (gt2d, shape free) 8 full fits mended S5's sitting pose (PA-MPJPE 268 ->
    # 172 mm) but the lowest energy picked a worse S8 (37 -> 62 mm): one view's energy ranks poorly.
    full_fit_headings: int = Field(1, ge=1)

    @staticmethod
    def ablation(name: Ablation, **overrides) -> "MonocularConfig":
        flags = {
            "full": {},
            "no_camera": {"use_camera": False},
            "no_shape": {"use_shape": False},
            "no_structure": {"use_structure": False},
            "no_context": {"use_camera": False, "use_shape": False, "use_structure": False},
        }[name]
        return MonocularConfig(**{**flags, **overrides})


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
        orient, transl = fitting.best_headings(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters)
        pose = None
    term = structure if (cfg.use_structure and cfg.use_camera and structure is not None) else None
    fit_cfg = cfg.fit
    if term is not None:
        stages = tuple(st.model_copy(update={"structure": False}) for st in fit_cfg.stages) + (fitting.FitStage(iters=cfg.structure_iters),)
        fit_cfg = fit_cfg.model_copy(update={
            "weights": fit_cfg.weights.model_copy(update={"structure": cfg.structure_weight}), "stages": stages,
        })
    prob = fitting.Problem.build(
        fitting.SINGLE, [[c] for c in cams], ks[:, None], cs[:, None], ss[:, None], orient[:, None], transl[:, None],
        shape, model.num_pose, pose=pose, dtype=model.dtype, shape_fixed=shape_fixed, structure=term,
    )
    res = fitting.fit(model, prob, fit_cfg)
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
    o_all, t_all, e_all = fitting.heading_candidates(model, cams, ks, cs, ss, shape, cfg.fit, cfg.n_yaw, cfg.hypothesis_iters)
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
