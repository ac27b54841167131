"""The solvers over the energy terms (terms.py), and `fit`, the fitter's entry point.

The default solver is a batched Levenberg-Marquardt: every term is a sum of squared residuals, each
component has its own damping and accept/reject test on the same energies the step was taken on.
It converges in tens of iterations where Adam needs hundreds; Adam remains for body models without
analytic Jacobians (no `posed_terms`).
"""

from __future__ import annotations

import dataclasses
import math

import torch

from services.humans.body.interface import BodyModel, BodyParams
from services.humans.body.so3 import rotmat_to_rotvec, rotvec_to_rotmat
from services.humans.fit.forward import bodies_at
from services.humans.fit.jacobians import jacobians_at
from services.humans.fit.config import FitConfig, FitStage
from services.humans.fit.problem import Bodies, FitContext, FitResult, Problem, Vars, index_maps
from services.humans.fit.terms import Reprojection, energy_terms


@dataclasses.dataclass
class Evaluation:
    energy: torch.Tensor  # [C] total over the terms
    bodies: Bodies


def evaluate(ctx: FitContext, v: Vars, with_structure: bool) -> Evaluation:
    bodies = bodies_at(ctx, v, with_structure and ctx.prob.structure is not None)
    energy = bodies.joints.new_zeros(ctx.prob.n_components)
    for term in energy_terms(ctx, with_structure):
        energy = energy + term.energy(bodies, v)
    return Evaluation(energy, bodies)


def linearize(ctx: FitContext, v: Vars, stage: FitStage, ev: Evaluation, with_structure: bool, cache: dict
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """Residuals r [C,n] and Jacobian [C,n,n_par] of every term at v (IRLS weights frozen)."""
    jac = jacobians_at(ctx, v, ev.bodies, stage.free, cache)
    rows = [row for term in energy_terms(ctx, with_structure) for row in term.rows(ev.bodies, v, jac)]
    return torch.cat([r for r, _ in rows], 1), torch.cat([j for _, j in rows], 1)


# ----------------------------------------------------------------------------- Levenberg-Marquardt
def _lm(ctx: FitContext, v: Vars, stage: FitStage, use_structure: bool) -> tuple[Vars, int]:
    C = ctx.prob.n_components
    lam = torch.full((C,), ctx.cfg.lm_damping, dtype=v.transl.dtype)
    ev = evaluate(ctx, v, use_structure)
    done = 0
    cache: dict = {}
    settled = torch.zeros(C, dtype=torch.bool)
    for it in range(stage.iters):
        done = it + 1
        with torch.no_grad():
            r, J = linearize(ctx, v, stage, ev, use_structure, cache)
            H = J.transpose(1, 2) @ J
            g = J.transpose(1, 2) @ r[..., None]
            diag = torch.diagonal(H, dim1=1, dim2=2)
            eps = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-12)
            A = H + torch.diag_embed(lam[:, None] * diag + eps)
            delta = -torch.linalg.solve(A, g)[..., 0]
            trial = v.moved(*v.split(delta))
            ev_new = evaluate(ctx, trial, use_structure)
            better = ev_new.energy < ev.energy
            gain = (ev.energy - ev_new.energy) / ev.energy.clamp(min=1e-12)
            v = trial.where(better, v)
            ev = _merge(ev_new, ev, better)
            lam = torch.where(better, (lam / 3).clamp(min=1e-7), (lam * 4).clamp(max=1e7))
            # Converged: an accepted step that barely helped, or damping at its ceiling.
            settled = settled | (better & (gain < ctx.cfg.lm_tolerance)) | (lam >= 1e7)
            if bool(settled.all()):
                break
    return v, done


def _pick(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise select; rows of a/b are components, or component-major bodies (C*nb)."""
    m = mask if a.shape[0] == mask.shape[0] else mask.repeat_interleave(a.shape[0] // mask.shape[0])
    return torch.where(m.reshape(-1, *([1] * (a.dim() - 1))), a, b)


def _merge(new: Evaluation, old: Evaluation, better: torch.Tensor) -> Evaluation:
    if bool(better.all()):
        return new
    if not bool(better.any()):
        return old
    nb, ob = new.bodies, old.bodies
    posed = None
    if nb.posed is not None and dataclasses.is_dataclass(nb.posed):
        posed = type(nb.posed)(*(_pick(better, getattr(nb.posed, f.name), getattr(ob.posed, f.name)) for f in dataclasses.fields(nb.posed)))
    elif nb.posed is not None:
        posed = _pick(better, nb.posed, ob.posed)
    verts = None if nb.vertices is None else _pick(better, nb.vertices, ob.vertices)
    bodies = Bodies(_pick(better, nb.joints, ob.joints), _pick(better, nb.height, ob.height), posed, verts)
    return Evaluation(_pick(better, new.energy, old.energy), bodies)


# ----------------------------------------------------------------------------- Adam (fallback)
def _adam(ctx: FitContext, v: Vars, stage: FitStage, use_structure: bool) -> tuple[Vars, int]:
    d_root = torch.zeros(*v.transl.shape[:2], 6, dtype=v.transl.dtype, requires_grad=True)
    d_pose = torch.zeros(*v.pose.shape[:3], 3, dtype=v.transl.dtype, requires_grad=True)
    d_shape = torch.zeros_like(v.shape, requires_grad=True)
    free = set(stage.free) - ({"shape"} if ctx.prob.shape_fixed else set())
    groups = [t for t, name in ((d_root, "root"), (d_pose, "pose"), (d_shape, "shape")) if name in free]
    opt = torch.optim.Adam(groups, lr=stage.lr)
    for it in range(stage.iters):
        for group in opt.param_groups:
            group["lr"] = stage.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * it / max(stage.iters - 1, 1))))
        opt.zero_grad(set_to_none=True)
        evaluate(ctx, v.moved(d_root, d_pose, d_shape), use_structure).energy.sum().backward()
        opt.step()
    with torch.no_grad():
        return v.moved(d_root, d_pose, d_shape), stage.iters


def fit(model: BodyModel, prob: Problem, config: FitConfig | None = None, cap: float = 0.5) -> FitResult:
    """Fit every component of the problem; stages free root / pose / shape in turn."""
    cfg = config or FitConfig()
    use_structure = prob.structure is not None and cfg.weights.structure > 0
    solver = cfg.solver if hasattr(model, "posed_terms") else "adam"
    fixed = None
    if prob.shape_fixed:
        with torch.no_grad():
            fixed = model.shape_state(prob.shape.reshape(-1, prob.shape.shape[-1]))
    ctx = FitContext(model, prob, cfg, fixed)
    v = Vars(prob.orient.clone(), prob.transl.clone(), rotvec_to_rotmat(prob.pose), prob.shape.clone())
    iterations = 0
    for stage in cfg.stages:
        if stage.iters == 0:
            continue
        v, n = (_lm if solver == "lm" else _adam)(ctx, v, stage, use_structure and stage.structure)
        iterations += n
    with torch.no_grad():
        ev = evaluate(ctx, v, prob.structure is not None)
    return _result(ctx, v, ev, iterations, cap)


def _result(ctx: FitContext, v: Vars, ev: Evaluation, iterations: int, cap: float) -> FitResult:
    prob = ctx.prob
    L, C = prob.layout, prob.n_components
    roots, poses, shapes = index_maps(L, C)
    conf = prob.conf
    csum = conf.sum(-1).clamp(min=1e-6)
    err = Reprojection(ctx).errors(ev.bodies)
    reproj_norm = (conf * err.clamp(max=cap)).sum(-1) / csum
    reproj_px = (conf * err * prob.scale[..., None]).sum(-1) / csum
    joints = ev.bodies.joints
    glob = [(joints[:, a] - joints[:, b]).norm(dim=-1).mean(-1) for a, b in L.glob_pairs]
    glob_m = torch.stack(glob, 1) if glob else joints.new_zeros(C, 0)
    params = BodyParams(
        rotmat_to_rotvec(v.pose.reshape(-1, *v.pose.shape[2:])[poses]),
        rotmat_to_rotvec(v.orient.reshape(-1, 3, 3)[roots]),
        v.transl.reshape(-1, 3)[roots],
        v.shape.reshape(-1, v.shape.shape[-1])[shapes],
    )
    height = ev.bodies.height[:, list(L.shape_of)]
    inside, verts = None, ev.bodies.vertices
    if prob.structure is not None and verts is not None:
        inside = prob.structure.inside_count(verts.reshape(C * L.n_bodies, -1, 3)).reshape(C, L.n_bodies)
    return FitResult(params.detach(), joints.detach(), height.detach(), reproj_px, reproj_norm, glob_m, ev.energy.detach(), inside, verts, iterations)
