"""The bodies of a problem at the solver's variables: world joints, heights and (for E_structure) vertices."""

from __future__ import annotations

import torch

from services.humans import skeleton
from services.humans.body.interface import BodyModel, BodyParams, ShapeState
from services.humans.body.so3 import rotmat_to_rotvec
from services.humans.fit.problem import Bodies, FitContext, Vars, index_maps


def canonical(model: BodyModel, state: ShapeState, pose_rot: torch.Tensor, shape: torch.Tensor):
    """The model's posed terms (joints and pose Jacobian factors) where it has them, else canonical joints."""
    if hasattr(model, "posed_terms"):
        return model.posed_terms(state, pose_rot)
    n = pose_rot.shape[0]
    zeros = pose_rot.new_zeros(n, 3)
    return model.posed(state, BodyParams(rotmat_to_rotvec(pose_rot), zeros, zeros, shape)).joints


def bodies_at(ctx: FitContext, v: Vars, with_vertices: bool) -> Bodies:
    """Every body of every component at `v`; the structure subset's vertices when `with_vertices`."""
    model, L = ctx.model, ctx.prob.layout
    C = ctx.prob.n_components
    roots, poses, shapes = index_maps(L, C)
    shape_flat = v.shape.reshape(C * L.n_shapes, -1)
    state = ctx.shape_state(shape_flat)
    pose_b = v.pose.reshape(C * L.n_poses, *v.pose.shape[2:])[poses]
    state_b = state.index(shapes)
    posed = canonical(model, state_b, pose_b, shape_flat[shapes])
    canon = posed.joints if hasattr(posed, "joints") else posed
    rot = v.orient.reshape(-1, 3, 3)[roots]
    tr = v.transl.reshape(-1, 3)[roots]
    joints = (canon @ rot.transpose(1, 2) + tr[:, None]).reshape(C, L.n_bodies, skeleton.NUM_JOINTS, 3)
    verts = None
    if with_vertices:
        vc = model.subset_vertices(state_b, pose_b)
        verts = (vc @ rot.transpose(1, 2) + tr[:, None]).reshape(C, L.n_bodies, -1, 3)
    return Bodies(joints, state.height.reshape(C, L.n_shapes), posed, verts)
