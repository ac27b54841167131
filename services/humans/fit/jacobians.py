"""Derivatives of the bodies w.r.t. a component's parameters, shared by every term's rows (terms.py).

Columns per component: each root (6: rotation increment, translation), each pose row (P*3 rotation
increments), each shape row (S sliders). The pose Jacobian is analytic (`posed_terms`), the shape
Jacobian comes from forward-mode AD over the sliders (refreshed every `shape_jacobian_every`
iterations), E_structure's row from reverse-mode autograd.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.autograd.forward_ad as fwAD

from services.humans import skeleton
from services.humans.body.so3 import left_jacobian_inv, rotmat_to_rotvec, skew
from services.humans.fit.problem import Bodies, FitContext, Free, Jacobians, Vars, index_maps


def shape_jacobian(ctx: FitContext, v: Vars) -> tuple[torch.Tensor, torch.Tensor]:
    """d canonical joints / d sliders [C*nb,23,3,S] and d height / d sliders [C*ns,S], forward-mode AD."""
    model, L, C = ctx.model, ctx.prob.layout, ctx.prob.n_components
    roots, poses, shapes = index_maps(L, C)
    shape_flat = v.shape.reshape(C * L.n_shapes, -1)
    S = shape_flat.shape[1]
    n_rows = shape_flat.shape[0]
    pose_b = v.pose.reshape(C * L.n_poses, *v.pose.shape[2:])[poses]
    nb = pose_b.shape[0]
    tangents = torch.eye(S, dtype=shape_flat.dtype)[:, None, :].expand(S, n_rows, S).reshape(S * n_rows, S)
    with fwAD.dual_level():
        dual = fwAD.make_dual(shape_flat.repeat(S, 1), tangents.contiguous())
        state = model.shape_state(dual)
        rep_shapes = (torch.arange(S)[:, None] * n_rows + shapes[None]).reshape(-1)
        terms = model.posed_terms(state.index(rep_shapes), pose_b.repeat(S, 1, 1, 1))
        dj = fwAD.unpack_dual(terms.joints).tangent
        dh = fwAD.unpack_dual(state.height).tangent
    dj = dj.reshape(S, nb, skeleton.NUM_JOINTS, 3).permute(1, 2, 3, 0)
    dh = dh.reshape(S, n_rows).T
    return dj, dh


def jacobians_at(ctx: FitContext, v: Vars, bodies: Bodies, free: Sequence[Free], cache: dict) -> Jacobians:
    """The Jacobians at `v` of the world joints and, for the freed parameters, of the pose axis-angles,
    the sliders and the heights. `cache` keeps the shape Jacobian between iterations."""
    model, prob, cfg = ctx.model, ctx.prob, ctx.cfg
    L, C = prob.layout, prob.n_components
    dtype = v.transl.dtype
    nr, npose, ns = L.n_roots, L.n_poses, L.n_shapes
    P, S = v.pose.shape[2], v.shape.shape[2]
    use_shape = "shape" in free and not prob.shape_fixed
    off_pose = nr * 6
    off_shape = off_pose + npose * P * 3
    n_par = off_shape + ns * S
    roots, _, _ = index_maps(L, C)
    joints = bodies.joints  # [C,nb,23,3]
    rot = v.orient.reshape(-1, 3, 3)[roots].reshape(C, L.n_bodies, 3, 3)
    tr = v.transl.reshape(-1, 3)[roots].reshape(C, L.n_bodies, 3)
    pose_j = bodies.posed.pose_jacobian().reshape(C, L.n_bodies, skeleton.NUM_JOINTS, 3, P * 3)
    if use_shape:
        if cache.get("age", cfg.shape_jacobian_every) >= cfg.shape_jacobian_every:
            cache["shape"] = shape_jacobian(ctx, v)
            cache["age"] = 0
        cache["age"] += 1
        dj_shape, dh_shape = cache["shape"]
        dj_shape = dj_shape.reshape(C, L.n_bodies, skeleton.NUM_JOINTS, 3, S)
    dJ = joints.new_zeros(C, L.n_bodies, skeleton.NUM_JOINTS, 3, n_par)
    for b in range(L.n_bodies):
        r0 = 6 * L.root_of[b]
        if "root" in free:
            dJ[:, b, :, :, r0 : r0 + 3] = -skew(joints[:, b] - tr[:, b, None])
            dJ[:, b, :, :, r0 + 3 : r0 + 6] = torch.eye(3, dtype=dtype)
        if "pose" in free:
            p0 = off_pose + L.pose_of[b] * P * 3
            dJ[:, b, :, :, p0 : p0 + P * 3] = torch.einsum("cde,ckef->ckdf", rot[:, b], pose_j[:, b])
        if use_shape:
            s0 = off_shape + L.shape_of[b] * S
            dJ[:, b, :, :, s0 : s0 + S] = torch.einsum("cde,ckes->ckds", rot[:, b], dj_shape[:, b])
    d_phi = None
    if "pose" in free:  # d log(R) through the inverse left Jacobian
        jl = left_jacobian_inv(rotmat_to_rotvec(v.pose))  # [C,np,P,3,3]
        d_phi = torch.zeros(C, npose, P, 3, n_par, dtype=dtype)
        for p in range(npose):
            for k in range(P):
                c0 = off_pose + (p * P + k) * 3
                d_phi[:, p, k, :, c0 : c0 + 3] = jl[:, p, k]
    d_shape = d_height = None
    if use_shape:
        d_shape = torch.zeros(C, ns, S, n_par, dtype=dtype)
        for s in range(ns):
            d_shape[:, s, :, off_shape + s * S : off_shape + (s + 1) * S] = torch.eye(S, dtype=dtype)
        d_height = dh_shape.reshape(C, ns, S)
    return Jacobians(dJ, tuple(free), d_phi, d_shape, d_height)


def structure_rows(ctx: FitContext, v: Vars, free: Sequence[Free], body_energy: Callable[[torch.Tensor], torch.Tensor]
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """One residual sqrt(E) per body for a per-body energy of the world vertices [C,nb,S,3] -> [C,nb],
    its Jacobian row from reverse-mode autograd."""
    with torch.enable_grad():
        model, prob = ctx.model, ctx.prob
        L, C = prob.layout, prob.n_components
        dtype = v.transl.dtype
        d_root = torch.zeros(C, L.n_roots, 6, dtype=dtype, requires_grad=True)
        d_pose = torch.zeros(*v.pose.shape[:3], 3, dtype=dtype, requires_grad=True)
        d_shape = torch.zeros_like(v.shape, requires_grad=True)
        moved = v.moved(d_root, d_pose, d_shape if not prob.shape_fixed else torch.zeros_like(v.shape))
        roots, poses, shapes = index_maps(L, C)
        state = ctx.fixed if ctx.fixed is not None else model.shape_state(moved.shape.reshape(C * L.n_shapes, -1))
        pose_b = moved.pose.reshape(-1, *moved.pose.shape[2:])[poses]
        vc = model.subset_vertices(state.index(shapes), pose_b)
        rot = moved.orient.reshape(-1, 3, 3)[roots]
        tr = moved.transl.reshape(-1, 3)[roots]
        verts = vc @ rot.transpose(1, 2) + tr[:, None]
        e = body_energy(verts.reshape(C, L.n_bodies, *verts.shape[1:]))
        rows_r, rows_j = [], []
        for b in range(L.n_bodies):
            # No vertex of this body in matter in any component: the energy's gradient is 0 there (GM'(0) = 0),
            # so the backward pass (most of this row's cost) is skipped.
            grads = ((None, None, None) if not bool(e[:, b].detach().any()) else
                     torch.autograd.grad(e[:, b].sum(), (d_root, d_pose, d_shape), retain_graph=True, allow_unused=True))
            g = [torch.zeros_like(x) if gx is None else gx for gx, x in zip(grads, (d_root, d_pose, d_shape))]
            if "root" not in free:
                g[0] = torch.zeros_like(g[0])
            if "pose" not in free:
                g[1] = torch.zeros_like(g[1])
            if "shape" not in free or prob.shape_fixed:
                g[2] = torch.zeros_like(g[2])
            grad = torch.cat([g[0].reshape(C, -1), g[1].reshape(C, -1), g[2].reshape(C, -1)], 1)
            r = e[:, b].detach().clamp(min=0).sqrt()
            rows_r.append(r[:, None])
            rows_j.append((grad / (2 * r.clamp(min=1e-6))[:, None])[:, None])
        return torch.cat(rows_r, 1), torch.cat(rows_j, 1)
