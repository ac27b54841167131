"""The batched fitting engine shared by multi-shot and monocular fitting.

A `Problem` is C independent *components* with one common `Layout`: a component is a few bodies
(e.g. the two detections of a candidate pair) seen by a few observations (one person's 2D keypoints
in one camera each). Bodies draw parameters from per-component tables through the layout's index
maps, which is how constraints are written without special cases:

* `root_of`, `pose_of`, `shape_of`: the root (orientation + translation), pose and shape rows of
  each body. Two bodies sharing a shape row are one person; sharing the pose row too, with separate
  roots, is one articulation seen from cameras with unknown extrinsics.
* `glob_pairs`: bodies whose world joints must agree (E_glob).

The default solver is a batched Levenberg-Marquardt: every energy is a sum of squared residuals
(the Geman-McClure reprojection term by iteratively reweighted least squares), the pose Jacobian
is analytic (`AnnyBody.posed_terms`), the shape Jacobian comes from forward-mode AD over the six
sliders, and each component has its own damping and accept/reject test. It converges in tens of
iterations where Adam needs hundreds. Adam remains for body models without analytic Jacobians.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal, Sequence

import numpy as np
import torch
import torch.autograd.forward_ad as fwAD
from pydantic import BaseModel, Field

from services.humans import priors, skeleton
from services.humans.body_model import BodyModel, BodyParams, ShapeState, rotmat_to_rotvec, rotvec_to_rotmat, skew
from services.humans.cameras import Camera
from services.humans.priors import PriorConfig
from services.humans.structure import StructureTerm

Free = Literal["root", "pose", "shape"]


class FitStage(BaseModel):
    iters: int = Field(ge=0)
    free: tuple[Free, ...] = ("root", "pose", "shape")
    lr: float = Field(0.03, gt=0.0)  # Adam only
    structure: bool = True  # E_structure in this stage (when the problem has a structure term)


class FitWeights(BaseModel):
    reproj: float = 1.0
    reproj_unit: float = Field(0.01, gt=0.0)  # residuals in units of this fraction of the person's size
    reproj_gm_sigma: float = Field(0.1, gt=0.0)  # Geman-McClure scale, fraction of the person's size
    glob: float = 1.0
    glob_unit_m: float = Field(0.02, gt=0.0)
    pose_l2: float = 0.02
    limits: float = 5.0
    shape_bounds: float = 100.0
    height: float = 0.01
    shape_l2: float = 0.05
    structure: float = 0.0
    behind_camera: float = 100.0


class FitConfig(BaseModel):
    stages: tuple[FitStage, ...] = (FitStage(iters=8, free=("root",)), FitStage(iters=30))
    solver: Literal["lm", "adam"] = "lm"
    weights: FitWeights = Field(default_factory=FitWeights)
    prior: PriorConfig = Field(default_factory=PriorConfig)
    min_depth_m: float = Field(0.1, gt=0.0)
    lm_damping: float = Field(1e-3, gt=0.0)  # initial Marquardt lambda
    lm_tolerance: float = Field(1e-3, ge=0.0)  # stop when no component improves by this relative amount
    # The shape Jacobian (forward-mode AD over the sliders) dominates an iteration's cost and changes
    # slowly: refresh it every k iterations, reuse it in between (accept/reject keeps LM monotone).
    shape_jacobian_every: int = Field(4, ge=1)


@dataclasses.dataclass(frozen=True)
class Layout:
    root_of: tuple[int, ...]
    pose_of: tuple[int, ...]
    shape_of: tuple[int, ...]
    obs_body: tuple[int, ...]  # body of each observation
    glob_pairs: tuple[tuple[int, int], ...] = ()

    @property
    def n_bodies(self) -> int:
        return len(self.root_of)

    @property
    def n_roots(self) -> int:
        return max(self.root_of) + 1

    @property
    def n_poses(self) -> int:
        return max(self.pose_of) + 1

    @property
    def n_shapes(self) -> int:
        return max(self.shape_of) + 1

    @property
    def n_obs(self) -> int:
        return len(self.obs_body)


SINGLE = Layout((0,), (0,), (0,), (0,))
PAIR_GLOB = Layout((0, 1), (0, 1), (0, 0), (0, 1), ((0, 1),))  # calibrated shot change
PAIR_SHARED_POSE = Layout((0, 1), (0, 0), (0, 0), (0, 1))  # unknown extrinsics
ONE_BODY_TWO_VIEWS = Layout((0,), (0,), (0,), (0, 0))  # E_glob taken to the limit: one body


@dataclasses.dataclass
class Problem:
    layout: Layout
    K: torch.Tensor  # [C,O,3,3]
    R: torch.Tensor  # [C,O,3,3] world -> camera
    t: torch.Tensor  # [C,O,3]
    keypoints: torch.Tensor  # [C,O,23,2]
    conf: torch.Tensor  # [C,O,23]
    scale: torch.Tensor  # [C,O] person size, pixels
    orient: torch.Tensor  # [C,nr,3,3] initial root rotations
    transl: torch.Tensor  # [C,nr,3]
    pose: torch.Tensor  # [C,np,P,3] initial axis-angle
    shape: torch.Tensor  # [C,ns,S]
    shape_fixed: bool = False
    structure: StructureTerm | None = None

    @property
    def n_components(self) -> int:
        return int(self.keypoints.shape[0])

    @staticmethod
    def build(
        layout: Layout,
        cameras: Sequence[Sequence[Camera]],
        keypoints: np.ndarray,
        conf: np.ndarray,
        scale: np.ndarray,
        orient: np.ndarray,
        transl: np.ndarray,
        shape: torch.Tensor,
        num_pose: int,
        pose: np.ndarray | None = None,
        dtype: torch.dtype = torch.float32,
        shape_fixed: bool = False,
        structure: StructureTerm | None = None,
    ) -> "Problem":
        """From numpy: cameras[c][o], keypoints [C,O,23,2], conf [C,O,23], scale [C,O], orient
        [C,nr,3,3], transl [C,nr,3], shape [C,ns,S], pose [C,np,P,3] (zeros if None)."""
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        C = len(cameras)
        K = t([[cam.K for cam in row] for row in cameras]).reshape(C, layout.n_obs, 3, 3)
        R = t([[cam.R for cam in row] for row in cameras]).reshape(C, layout.n_obs, 3, 3)
        tt = t([[cam.t for cam in row] for row in cameras]).reshape(C, layout.n_obs, 3)
        pose_t = torch.zeros(C, layout.n_poses, num_pose, 3, dtype=dtype) if pose is None else t(pose)
        return Problem(
            layout, K, R, tt, t(keypoints), t(conf), t(scale), t(orient), t(transl), pose_t,
            shape.to(dtype).reshape(C, layout.n_shapes, -1).clone(), shape_fixed, structure,
        )


@dataclasses.dataclass
class FitResult:
    params: BodyParams  # [C*nb] bodies, component-major
    joints: torch.Tensor  # [C,nb,23,3] world
    height: torch.Tensor  # [C,nb]
    reproj_px: torch.Tensor  # [C,O] confidence-weighted mean pixel error
    reproj_norm: torch.Tensor  # [C,O] the same / person size, each joint capped at `cap`
    glob_m: torch.Tensor  # [C,G] mean world distance between the paired bodies' joints
    energy: torch.Tensor  # [C] final total energy
    structure_inside: torch.Tensor | None  # [C,nb] subset vertices inside matter
    vertices: torch.Tensor | None  # [C,nb,S,3] structure subset, when a structure term is set
    iterations: int


@dataclasses.dataclass
class _Vars:
    orient: torch.Tensor  # [C,nr,3,3]
    transl: torch.Tensor  # [C,nr,3]
    pose: torch.Tensor  # [C,np,P,3,3]
    shape: torch.Tensor  # [C,ns,S]

    def where(self, mask: torch.Tensor, other: "_Vars") -> "_Vars":
        def sel(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            return torch.where(mask.reshape(-1, *([1] * (a.dim() - 1))), a, b)

        return _Vars(sel(self.orient, other.orient), sel(self.transl, other.transl), sel(self.pose, other.pose), sel(self.shape, other.shape))


def _index_maps(layout: Layout, C: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat row indices of every body's root, pose and shape: [C*nb] each, component-major."""
    base = torch.arange(C)[:, None]
    roots = (base * layout.n_roots + torch.tensor(layout.root_of)[None]).reshape(-1)
    poses = (base * layout.n_poses + torch.tensor(layout.pose_of)[None]).reshape(-1)
    shapes = (base * layout.n_shapes + torch.tensor(layout.shape_of)[None]).reshape(-1)
    return roots, poses, shapes


def _canonical(model: BodyModel, state: ShapeState, pose_rot: torch.Tensor, shape: torch.Tensor):
    if hasattr(model, "posed_terms"):
        return model.posed_terms(state, pose_rot)
    n = pose_rot.shape[0]
    zeros = pose_rot.new_zeros(n, 3)
    return model.posed(state, BodyParams(rotmat_to_rotvec(pose_rot), zeros, zeros, shape)).joints


@dataclasses.dataclass
class _Eval:
    energy: torch.Tensor  # [C]
    joints: torch.Tensor  # [C,nb,23,3] world
    height: torch.Tensor  # [C,ns]
    err: torch.Tensor  # [C,O,23] residual / person size
    terms: object | None
    vertices: torch.Tensor | None  # [C,nb,S,3]


def _evaluate(model: BodyModel, prob: Problem, v: _Vars, cfg: FitConfig, fixed: ShapeState | None, with_structure: bool) -> _Eval:
    L, C, w = prob.layout, prob.n_components, cfg.weights
    roots, poses, shapes = _index_maps(L, C)
    shape_flat = v.shape.reshape(C * L.n_shapes, -1)
    state = fixed if fixed is not None else model.shape_state(shape_flat)
    pose_b = v.pose.reshape(C * L.n_poses, *v.pose.shape[2:])[poses]
    state_b = state.index(shapes)
    terms = _canonical(model, state_b, pose_b, shape_flat[shapes])
    canon = terms.joints if hasattr(terms, "joints") else terms
    rot = v.orient.reshape(-1, 3, 3)[roots]
    tr = v.transl.reshape(-1, 3)[roots]
    joints = (canon @ rot.transpose(1, 2) + tr[:, None]).reshape(C, L.n_bodies, skeleton.NUM_JOINTS, 3)
    energy = joints.new_zeros(C)
    # Reprojection and points behind the camera.
    pts = joints[:, list(L.obs_body)]  # [C,O,23,3]
    pc = torch.einsum("cokd,coed->coke", pts, prob.R) + prob.t[:, :, None]
    z = pc[..., 2].clamp(min=cfg.min_depth_m)
    uv = pc[..., :2] / z[..., None]
    pix = torch.einsum("coke,cofe->cokf", uv, prob.K[..., :2, :2]) + prob.K[:, :, None, :2, 2]
    res = (pix - prob.keypoints) / prob.scale[..., None, None]
    sq = (res * res).sum(-1)
    csum = prob.conf.sum(-1).clamp(min=1e-6)
    robust = priors.gmof(sq, w.reproj_gm_sigma) / w.reproj_unit**2
    energy = energy + w.reproj * ((prob.conf * robust).sum(-1) / csum).sum(-1)
    behind = torch.relu(cfg.min_depth_m - pc[..., 2]) * (prob.conf > 0)
    energy = energy + w.behind_camera * (behind**2).sum((-1, -2))
    for a, b in L.glob_pairs:
        d2 = ((joints[:, a] - joints[:, b]) ** 2).sum(-1).mean(-1)
        energy = energy + w.glob * d2 / w.glob_unit_m**2
    # Pose priors on each pose row.
    phi = rotmat_to_rotvec(v.pose)  # [C,np,P,3]
    flat_phi = phi.reshape(-1, *phi.shape[2:])
    pose_e = w.pose_l2 * priors.pose_l2(flat_phi) + w.limits * priors.joint_limits(flat_phi, model.hinges, cfg.prior.hinge_off_axis_weight)
    energy = energy + pose_e.reshape(C, -1).sum(-1)
    height = state.height.reshape(C, L.n_shapes)
    if not prob.shape_fixed:
        hidx = model.shape_names.index("height") if "height" in model.shape_names else None
        average = model.default_shape(1)
        shape_e = w.shape_bounds * priors.shape_bounds(shape_flat, model.shape_range) + w.shape_l2 * priors.shape_l2(shape_flat, average, hidx)
        shape_e = shape_e + w.height * priors.height_prior(state.height, cfg.prior)
        energy = energy + shape_e.reshape(C, -1).sum(-1)
    verts = None
    if with_structure and prob.structure is not None:
        vc = model.subset_vertices(state_b, pose_b)
        verts = (vc @ rot.transpose(1, 2) + tr[:, None]).reshape(C, L.n_bodies, -1, 3)
        if w.structure > 0:
            energy = energy + w.structure * prob.structure.energy(verts.reshape(C * L.n_bodies, -1, 3)).reshape(C, -1).sum(-1)
    return _Eval(energy, joints, height, sq.sqrt(), terms, verts)


# ----------------------------------------------------------------------------- Levenberg-Marquardt
def _left_jacobian_inv(phi: torch.Tensor) -> torch.Tensor:
    """Inverse left Jacobian of SO(3) at axis-angle phi [...,3] -> [...,3,3]."""
    theta = phi.norm(dim=-1, keepdim=True)[..., None].clamp(min=1e-8)
    k = skew(phi)
    small = theta < 1e-3
    half = theta / 2
    coef = torch.where(small, torch.full_like(theta, 1.0 / 12.0), (1 - half * torch.cos(half) / torch.sin(half).clamp(min=1e-12)) / theta**2)
    eye = torch.eye(3, dtype=phi.dtype).expand_as(k)
    return eye - 0.5 * k + coef * (k @ k)


def _shape_jacobian(model: BodyModel, prob: Problem, v: _Vars) -> tuple[torch.Tensor, torch.Tensor]:
    """d canonical joints / d sliders [C*nb,23,3,S] and d height / d sliders [C*ns,S], forward-mode AD."""
    L, C = prob.layout, prob.n_components
    roots, poses, shapes = _index_maps(L, C)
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


def _linearize(model: BodyModel, prob: Problem, v: _Vars, cfg: FitConfig, fixed: ShapeState | None, free: Sequence[Free], ev: _Eval, cache: dict):
    """Residual vector r [C,n] and Jacobian [C,n,n_par] at v (IRLS weights frozen), with n_par the
    component's root (6 each: rotation increment, translation), pose (P*3 each) and shape columns."""
    L, C, w = prob.layout, prob.n_components, cfg.weights
    dtype = v.transl.dtype
    nr, npose, ns = L.n_roots, L.n_poses, L.n_shapes
    P, S = v.pose.shape[2], v.shape.shape[2]
    use_shape = "shape" in free and not prob.shape_fixed
    off_pose = nr * 6
    off_shape = off_pose + npose * P * 3
    n_par = off_shape + ns * S
    roots, _, _ = _index_maps(L, C)
    terms = ev.terms
    joints = ev.joints  # [C,nb,23,3]
    rot = v.orient.reshape(-1, 3, 3)[roots].reshape(C, L.n_bodies, 3, 3)
    tr = v.transl.reshape(-1, 3)[roots].reshape(C, L.n_bodies, 3)
    pose_j = terms.pose_jacobian().reshape(C, L.n_bodies, skeleton.NUM_JOINTS, 3, P * 3)
    if use_shape:
        if cache.get("age", cfg.shape_jacobian_every) >= cfg.shape_jacobian_every:
            cache["shape"] = _shape_jacobian(model, prob, v)
            cache["age"] = 0
        cache["age"] += 1
        dj_shape, dh_shape = cache["shape"]
        dj_shape = dj_shape.reshape(C, L.n_bodies, skeleton.NUM_JOINTS, 3, S)
    # d world joints / d component parameters, per body: [C,nb,23,3,n_par]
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
    rs: list[torch.Tensor] = []
    js: list[torch.Tensor] = []
    # Reprojection (IRLS) and behind-camera.
    obs_b = list(L.obs_body)
    pts = joints[:, obs_b]
    pc = torch.einsum("cokd,coed->coke", pts, prob.R) + prob.t[:, :, None]
    z = pc[..., 2].clamp(min=cfg.min_depth_m)
    fx, fy = prob.K[..., 0, 0][..., None], prob.K[..., 1, 1][..., None]
    uv = pc[..., :2] / z[..., None]
    pix = torch.einsum("coke,cofe->cokf", uv, prob.K[..., :2, :2]) + prob.K[:, :, None, :2, 2]
    scale = prob.scale[..., None, None]
    e = (pix - prob.keypoints) / scale
    sq = (e * e).sum(-1)
    s2 = w.reproj_gm_sigma**2
    irls = s2 * s2 / (s2 + sq) ** 2
    weight = w.reproj * prob.conf * irls / (prob.conf.sum(-1, keepdim=True).clamp(min=1e-6) * w.reproj_unit**2)
    sw = weight.sqrt()[..., None]
    zeros = torch.zeros_like(z)
    duv = torch.stack(
        [torch.stack([fx / z, zeros, -fx * pc[..., 0] / z**2], -1), torch.stack([zeros, fy / z, -fy * pc[..., 1] / z**2], -1)], -2
    )  # [C,O,23,2,3] d pixels / d camera coords
    duv_dJ = torch.einsum("cokab,cobd->cokad", duv, prob.R)
    dJ_obs = dJ[:, obs_b]  # [C,O,23,3,n_par]
    rs.append((sw * e).reshape(C, -1))
    js.append((sw[..., None] / scale[..., None] * torch.einsum("cokad,cokdn->cokan", duv_dJ, dJ_obs)).reshape(C, -1, n_par))
    behind_active = ((pc[..., 2] < cfg.min_depth_m) & (prob.conf > 0)).to(dtype)
    sb = math.sqrt(w.behind_camera)
    rs.append((sb * torch.relu(cfg.min_depth_m - pc[..., 2]) * behind_active).reshape(C, -1))
    js.append((-sb * behind_active[..., None] * torch.einsum("cod,cokdn->cokn", prob.R[:, :, 2], dJ_obs)).reshape(C, -1, n_par))
    # E_glob.
    sg = math.sqrt(w.glob / skeleton.NUM_JOINTS) / w.glob_unit_m
    for a, b in L.glob_pairs:
        rs.append((sg * (joints[:, a] - joints[:, b])).reshape(C, -1))
        js.append((sg * (dJ[:, a] - dJ[:, b])).reshape(C, -1, n_par))
    # Pose priors: L2 on axis-angle and hinge limits, through the inverse left Jacobian of log.
    if "pose" in free:
        phi = rotmat_to_rotvec(v.pose)  # [C,np,P,3]
        jl = _left_jacobian_inv(phi)  # [C,np,P,3,3]
        eye_blocks = torch.zeros(C, npose, P, 3, n_par, dtype=dtype)
        for p in range(npose):
            for k in range(P):
                c0 = off_pose + (p * P + k) * 3
                eye_blocks[:, p, k, :, c0 : c0 + 3] = jl[:, p, k]
        sp = math.sqrt(w.pose_l2)
        rs.append((sp * phi).reshape(C, -1))
        js.append((sp * eye_blocks).reshape(C, -1, n_par))
        sl = math.sqrt(w.limits)
        so = math.sqrt(w.limits * cfg.prior.hinge_off_axis_weight)
        for h in model.hinges:
            a = torch.tensor(h.axis, dtype=dtype)
            ph = phi[:, :, h.pose_index]  # [C,np,3]
            blk = eye_blocks[:, :, h.pose_index]  # [C,np,3,n_par]
            theta = ph @ a
            dtheta = torch.einsum("d,cpdn->cpn", a, blk)
            under, over = (theta < 0).to(dtype), (theta > h.max_angle).to(dtype)
            rs.append(sl * torch.relu(-theta))
            js.append(-sl * under[..., None] * dtheta)
            rs.append(sl * torch.relu(theta - h.max_angle))
            js.append(sl * over[..., None] * dtheta)
            proj = torch.eye(3, dtype=dtype) - torch.outer(a, a)
            rs.append((so * ph @ proj.T).reshape(C, -1))
            js.append((so * torch.einsum("de,cpen->cpdn", proj, blk)).reshape(C, -1, n_par))
    if use_shape:
        shape = v.shape  # [C,ns,S]
        cols = torch.zeros(C, ns, S, n_par, dtype=dtype)
        for s in range(ns):
            cols[:, s, :, off_shape + s * S : off_shape + (s + 1) * S] = torch.eye(S, dtype=dtype)
        sbnd = math.sqrt(w.shape_bounds)
        beyond = priors.shape_outside(shape, model.shape_range)
        outside = (beyond != 0).to(dtype)
        rs.append((sbnd * beyond).reshape(C, -1))
        js.append((sbnd * outside[..., None] * cols).reshape(C, -1, n_par))
        keep = [i for i, name in enumerate(model.shape_names) if name != "height"]
        sl2 = math.sqrt(w.shape_l2)
        average = model.default_shape(1).to(dtype)[0, keep]
        rs.append((sl2 * (shape[..., keep] - average)).reshape(C, -1))
        js.append((sl2 * cols[:, :, keep]).reshape(C, -1, n_par))
        sh = math.sqrt(w.height) / cfg.prior.height_std_m
        dh = dh_shape.reshape(C, ns, S)
        rs.append(sh * (ev.height - cfg.prior.height_mean_m))
        js.append(sh * torch.einsum("cps,cpsn->cpn", dh, cols))
    if ev.vertices is not None and w.structure > 0 and prob.structure is not None:
        r_s, j_s = _structure_rows(model, prob, v, cfg, fixed, free)
        rs.append(r_s)
        js.append(j_s)
    return torch.cat(rs, 1), torch.cat(js, 1)


def _structure_rows(model, prob: Problem, v: _Vars, cfg: FitConfig, fixed, free):
    """E_structure per body as one residual sqrt(E), its Jacobian row from reverse-mode autograd."""
    with torch.enable_grad():
        return _structure_rows_grad(model, prob, v, cfg, fixed, free)


def _structure_rows_grad(model, prob: Problem, v: _Vars, cfg: FitConfig, fixed, free):
    L, C = prob.layout, prob.n_components
    dtype = v.transl.dtype
    d_root = torch.zeros(C, L.n_roots, 6, dtype=dtype, requires_grad=True)
    d_pose = torch.zeros(*v.pose.shape[:3], 3, dtype=dtype, requires_grad=True)
    d_shape = torch.zeros_like(v.shape, requires_grad=True)
    moved = _apply(v, d_root, d_pose, d_shape if not prob.shape_fixed else torch.zeros_like(v.shape))
    roots, poses, shapes = _index_maps(L, C)
    state = fixed if fixed is not None else model.shape_state(moved.shape.reshape(C * L.n_shapes, -1))
    pose_b = moved.pose.reshape(-1, *moved.pose.shape[2:])[poses]
    vc = model.subset_vertices(state.index(shapes), pose_b)
    rot = moved.orient.reshape(-1, 3, 3)[roots]
    tr = moved.transl.reshape(-1, 3)[roots]
    verts = vc @ rot.transpose(1, 2) + tr[:, None]
    e = cfg.weights.structure * prob.structure.energy(verts).reshape(C, L.n_bodies)
    rows_r, rows_j = [], []
    for b in range(L.n_bodies):
        grads = torch.autograd.grad(e[:, b].sum(), (d_root, d_pose, d_shape), retain_graph=True, allow_unused=True)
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


def _apply(v: _Vars, d_root: torch.Tensor, d_pose: torch.Tensor, d_shape: torch.Tensor) -> _Vars:
    return _Vars(
        rotvec_to_rotmat(d_root[..., :3]) @ v.orient,
        v.transl + d_root[..., 3:],
        rotvec_to_rotmat(d_pose) @ v.pose,
        v.shape + d_shape,
    )


def _split(delta: torch.Tensor, v: _Vars) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    C, nr = v.transl.shape[:2]
    npose, P = v.pose.shape[1:3]
    n_root, n_pose = nr * 6, npose * P * 3
    return (
        delta[:, :n_root].reshape(C, nr, 6),
        delta[:, n_root : n_root + n_pose].reshape(C, npose, P, 3),
        delta[:, n_root + n_pose :].reshape(v.shape.shape),
    )


def _lm(model: BodyModel, prob: Problem, v: _Vars, cfg: FitConfig, fixed, stage: FitStage, use_structure: bool) -> tuple[_Vars, int]:
    C = prob.n_components
    lam = torch.full((C,), cfg.lm_damping, dtype=v.transl.dtype)
    ev = _evaluate(model, prob, v, cfg, fixed, use_structure)
    done = 0
    cache: dict = {}
    settled = torch.zeros(C, dtype=torch.bool)
    for it in range(stage.iters):
        done = it + 1
        with torch.no_grad():
            r, J = _linearize(model, prob, v, cfg, fixed, stage.free, ev, cache)
            H = J.transpose(1, 2) @ J
            g = J.transpose(1, 2) @ r[..., None]
            diag = torch.diagonal(H, dim1=1, dim2=2)
            eps = 1e-9 * diag.mean(-1, keepdim=True).clamp(min=1e-12)
            A = H + torch.diag_embed(lam[:, None] * diag + eps)
            delta = -torch.linalg.solve(A, g)[..., 0]
            trial = _apply(v, *_split(delta, v))
            ev_new = _evaluate(model, prob, trial, cfg, fixed, use_structure)
            better = ev_new.energy < ev.energy
            gain = (ev.energy - ev_new.energy) / ev.energy.clamp(min=1e-12)
            v = trial.where(better, v)
            ev = _merge(ev_new, ev, better)
            lam = torch.where(better, (lam / 3).clamp(min=1e-7), (lam * 4).clamp(max=1e7))
            # Converged: an accepted step that barely helped, or damping at its ceiling.
            settled = settled | (better & (gain < cfg.lm_tolerance)) | (lam >= 1e7)
            if bool(settled.all()):
                break
    return v, done


def _pick(mask: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise select; rows of a/b are components, or component-major bodies (C*nb)."""
    m = mask if a.shape[0] == mask.shape[0] else mask.repeat_interleave(a.shape[0] // mask.shape[0])
    return torch.where(m.reshape(-1, *([1] * (a.dim() - 1))), a, b)


def _merge(new: _Eval, old: _Eval, better: torch.Tensor) -> _Eval:
    if bool(better.all()):
        return new
    if not bool(better.any()):
        return old
    terms = None
    if new.terms is not None and dataclasses.is_dataclass(new.terms):
        terms = type(new.terms)(*(_pick(better, getattr(new.terms, f.name), getattr(old.terms, f.name)) for f in dataclasses.fields(new.terms)))
    elif new.terms is not None:
        terms = _pick(better, new.terms, old.terms)
    verts = None if new.vertices is None else _pick(better, new.vertices, old.vertices)
    return _Eval(
        _pick(better, new.energy, old.energy), _pick(better, new.joints, old.joints), _pick(better, new.height, old.height),
        _pick(better, new.err, old.err), terms, verts,
    )


# ----------------------------------------------------------------------------- Adam (fallback)
def _adam(model, prob: Problem, v: _Vars, cfg: FitConfig, fixed, stage: FitStage, use_structure: bool) -> tuple[_Vars, int]:
    d_root = torch.zeros(*v.transl.shape[:2], 6, dtype=v.transl.dtype, requires_grad=True)
    d_pose = torch.zeros(*v.pose.shape[:3], 3, dtype=v.transl.dtype, requires_grad=True)
    d_shape = torch.zeros_like(v.shape, requires_grad=True)
    free = set(stage.free) - ({"shape"} if prob.shape_fixed else set())
    groups = [t for t, name in ((d_root, "root"), (d_pose, "pose"), (d_shape, "shape")) if name in free]
    opt = torch.optim.Adam(groups, lr=stage.lr)
    for it in range(stage.iters):
        for group in opt.param_groups:
            group["lr"] = stage.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * it / max(stage.iters - 1, 1))))
        opt.zero_grad(set_to_none=True)
        ev = _evaluate(model, prob, _apply(v, d_root, d_pose, d_shape), cfg, fixed, use_structure)
        ev.energy.sum().backward()
        opt.step()
    with torch.no_grad():
        return _apply(v, d_root, d_pose, d_shape), stage.iters


def fit(model: BodyModel, prob: Problem, config: FitConfig | None = None, cap: float = 0.5) -> FitResult:
    """Fit every component of the problem; stages free root / pose / shape in turn."""
    cfg = config or FitConfig()
    use_structure = prob.structure is not None and cfg.weights.structure > 0
    solver = cfg.solver if hasattr(model, "posed_terms") else "adam"
    fixed = None
    if prob.shape_fixed:
        with torch.no_grad():
            fixed = model.shape_state(prob.shape.reshape(-1, prob.shape.shape[-1]))
    v = _Vars(prob.orient.clone(), prob.transl.clone(), rotvec_to_rotmat(prob.pose), prob.shape.clone())
    iterations = 0
    for stage in cfg.stages:
        if stage.iters == 0:
            continue
        v, n = (_lm if solver == "lm" else _adam)(model, prob, v, cfg, fixed, stage, use_structure and stage.structure)
        iterations += n
    with torch.no_grad():
        ev = _evaluate(model, prob, v, cfg, fixed, prob.structure is not None)
    return _result(model, prob, v, ev, iterations, cap)


def _result(model, prob: Problem, v: _Vars, ev: _Eval, iterations: int, cap: float) -> FitResult:
    L, C = prob.layout, prob.n_components
    roots, poses, shapes = _index_maps(L, C)
    conf = prob.conf
    csum = conf.sum(-1).clamp(min=1e-6)
    reproj_norm = (conf * ev.err.clamp(max=cap)).sum(-1) / csum
    reproj_px = (conf * ev.err * prob.scale[..., None]).sum(-1) / csum
    glob = [(ev.joints[:, a] - ev.joints[:, b]).norm(dim=-1).mean(-1) for a, b in L.glob_pairs]
    glob_m = torch.stack(glob, 1) if glob else ev.joints.new_zeros(C, 0)
    params = BodyParams(
        rotmat_to_rotvec(v.pose.reshape(-1, *v.pose.shape[2:])[poses]),
        rotmat_to_rotvec(v.orient.reshape(-1, 3, 3)[roots]),
        v.transl.reshape(-1, 3)[roots],
        v.shape.reshape(-1, v.shape.shape[-1])[shapes],
    )
    height = ev.height[:, list(L.shape_of)]
    inside = None
    if prob.structure is not None and ev.vertices is not None:
        inside = prob.structure.inside_count(ev.vertices.reshape(C * L.n_bodies, -1, 3)).reshape(C, L.n_bodies)
    return FitResult(params.detach(), ev.joints.detach(), height.detach(), reproj_px, reproj_norm, glob_m, ev.energy.detach(), inside, ev.vertices, iterations)


# ----------------------------------------------------------------------------- initialisation
def canonical_frame(canonical_joints: torch.Tensor) -> torch.Tensor:
    """[3,3] columns (left, up, forward) of the body's canonical frame, from its rest joints [23,3]."""
    j = canonical_joints
    lsho, rsho, lhip, rhip = (j[i] for i in skeleton.TORSO)
    up = 0.5 * (lsho + rsho) - 0.5 * (lhip + rhip)
    up = up / up.norm()
    left = (lsho - rsho) + (lhip - rhip)
    left = left - (left @ up) * up
    left = left / left.norm()
    fwd = torch.linalg.cross(left, up)
    return torch.stack([left, up, fwd], 1)


def umeyama(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity (s, R, t) minimising sum w ||s R src + t - dst||^2; src/dst [N,3]."""
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    mu_s, mu_d = w @ src, w @ dst
    xs, xd = src - mu_s, dst - mu_d
    cov = (xd * w[:, None]).T @ xs
    u, d, vt = np.linalg.svd(cov)
    sign = np.ones(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1] = -1
    R = u @ np.diag(sign) @ vt
    var = float((w * (xs * xs).sum(1)).sum())
    s = float((d * sign).sum() / var) if with_scale and var > 0 else 1.0
    return s, R, mu_d - s * R @ mu_s


@dataclasses.dataclass(frozen=True)
class RootInit:
    orient: np.ndarray  # [3,3]
    transl: np.ndarray  # [3]
    height: float


def init_from_points(
    model: BodyModel, points: np.ndarray, weights: np.ndarray, height_range: tuple[float, float] = (1.3, 2.05)
) -> RootInit | None:
    """Root orientation, translation and height from 3D joints [23,3] (NaN = unknown) of one person.

    Aligns the canonical (average-shape) joints with a similarity; its scale gives the height.
    None when fewer than 4 joints (including at least 3 torso joints) are usable.
    """
    ok = np.isfinite(points).all(-1) & (weights > 0)
    if ok.sum() < 4 or ok[list(skeleton.TORSO)].sum() < 3:
        return None
    canon = model.canonical_joints(model.default_shape(1))[0].double().numpy()
    w = weights[ok] * np.where(np.isin(np.flatnonzero(ok), skeleton.TORSO), 3.0, 1.0)
    s, R, t = umeyama(canon[ok], points[ok], w)
    if not np.isfinite(s) or s <= 0:
        return None
    h0 = float(model.shape_state(model.default_shape(1)).height[0])
    return RootInit(R, t, float(np.clip(s * h0, *height_range)))


def monocular_hypotheses(
    model: BodyModel,
    camera: Camera,
    keypoints: np.ndarray,
    conf: np.ndarray,
    shape: torch.Tensor | None = None,
    n_yaw: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Candidate roots (orientations [H,3,3], translations [H,3], world) from one view.

    Depth from the least foreshortened torso segment and the focal length; up from the 2D torso
    (image up when the torso is not seen); `n_yaw` headings about that up axis, the first facing
    the camera.
    """
    shape = model.default_shape(1) if shape is None else shape.reshape(1, -1)
    canon_t = model.canonical_joints(shape)[0].double()
    frame = canonical_frame(canon_t).numpy()
    canon = canon_t.numpy()
    ls, rs, lh, rh = skeleton.TORSO
    f = 0.5 * (camera.K[0, 0] + camera.K[1, 1])
    seen = conf > 0
    depths = []
    for a, b in ((ls, lh), (rs, rh), (ls, rs), (lh, rh), (ls, rh), (rs, lh)):
        if seen[a] and seen[b]:
            l2 = np.linalg.norm(keypoints[a] - keypoints[b])
            if l2 > 2:
                depths.append(f * np.linalg.norm(canon[a] - canon[b]) / l2)
    if depths:
        depth = float(min(depths))
    else:
        pts = keypoints[seen]
        extent = float(np.ptp(pts[:, 1])) if len(pts) >= 2 else 0.0
        height = float(model.shape_state(shape).height[0])
        depth = f * height / max(extent, 10.0) if extent > 0 else 3.0
    depth = float(np.clip(depth, 0.3, 200.0))
    torso_seen = [i for i in skeleton.TORSO if seen[i]]
    used = torso_seen if torso_seen else list(np.flatnonzero(seen))
    centre_2d = keypoints[used].mean(0)
    ray = np.linalg.solve(camera.K, np.array([centre_2d[0], centre_2d[1], 1.0]))
    centre_cam = depth * ray / ray[2]
    up = np.array([0.0, -1.0, 0.0])
    if all(seen[i] for i in skeleton.TORSO):
        vec = 0.5 * (keypoints[ls] + keypoints[rs]) - 0.5 * (keypoints[lh] + keypoints[rh])
        if np.linalg.norm(vec) > 2:
            up = np.array([vec[0], vec[1], 0.0]) / np.linalg.norm(vec)
    toward = np.array([0.0, 0.0, -1.0])
    toward = toward - (toward @ up) * up
    toward /= np.linalg.norm(toward)
    side = np.cross(up, toward)
    c0 = canon[used].mean(0)
    orients, transls = [], []
    for k in range(n_yaw):
        yaw = 2 * np.pi * k / n_yaw
        fwd = np.cos(yaw) * toward + np.sin(yaw) * side
        target = np.stack([np.cross(up, fwd), up, fwd], 1)
        r_cam = target @ frame.T  # canonical -> camera
        root_cam = centre_cam - r_cam @ c0
        orients.append(camera.R.T @ r_cam)
        transls.append(camera.R.T @ (root_cam - camera.t))
    return np.stack(orients), np.stack(transls)


def best_headings(
    model: BodyModel,
    cameras: Sequence[Camera],
    keypoints: np.ndarray,
    conf: np.ndarray,
    scale: np.ndarray,
    shape: torch.Tensor,
    config: FitConfig,
    n_yaw: int = 4,
    iters: int = 5,
) -> tuple[np.ndarray, np.ndarray]:
    """Per detection (cameras[n] sees keypoints [n,23,2]), the best of `n_yaw` monocular headings after
    a short root-only fit with the shape [n,1,S] fixed. Returns orient [n,3,3], transl [n,3] (world)."""
    orient, transl, energy = heading_candidates(model, cameras, keypoints, conf, scale, shape, config, n_yaw, iters)
    pick = energy.argmin(1)
    rows = np.arange(len(cameras))
    return orient[rows, pick], transl[rows, pick]


def heading_candidates(
    model: BodyModel,
    cameras: Sequence[Camera],
    keypoints: np.ndarray,
    conf: np.ndarray,
    scale: np.ndarray,
    shape: torch.Tensor,
    config: FitConfig,
    n_yaw: int = 4,
    iters: int = 5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All `n_yaw` headings of each detection after the short root-only fit: orient [n,H,3,3],
    transl [n,H,3] (world) and the root-only fit's energy [n,H] (lower is better)."""
    n, H = len(cameras), n_yaw
    orient = np.zeros((n * H, 1, 3, 3))
    transl = np.zeros((n * H, 1, 3))
    for p in range(n):
        o, t = monocular_hypotheses(model, cameras[p], keypoints[p], conf[p], shape=shape[p, 0], n_yaw=H)
        orient[p * H : (p + 1) * H, 0] = o
        transl[p * H : (p + 1) * H, 0] = t
    rep = lambda a: np.repeat(a, H, axis=0)[:, None]  # noqa: E731
    prob = Problem.build(
        SINGLE, [[cameras[p]] for p in range(n) for _ in range(H)], rep(keypoints), rep(conf), rep(scale), orient, transl,
        shape.repeat_interleave(H, 0), model.num_pose, dtype=model.dtype, shape_fixed=True,
    )
    res = fit(model, prob, config.model_copy(update={"stages": (FitStage(iters=iters, free=("root",)),)}))
    orient_out = rotvec_to_rotmat(res.params.orient).double().numpy().reshape(n, H, 3, 3)
    return orient_out, res.params.transl.double().numpy().reshape(n, H, 3), res.energy.double().numpy().reshape(n, H)
