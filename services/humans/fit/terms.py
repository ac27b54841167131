"""The energy terms of the fitter, each written once: its energy and its linearisation side by side.

Every term is a sum of squares (the Geman-McClure reprojection term by iteratively reweighted least
squares), so `energy` gives one value per component [C] and `rows` the residuals r [C,n] and Jacobian
rows [C,n,n_par] with sum r^2 = energy at the current point (IRLS weights frozen there). Both solvers
(solvers.py) loop over the same list, `energy_terms(...)`:

| term | what it keeps | class |
| --- | --- | --- |
| reprojection | 2D keypoints on the projected joints (Geman-McClure, priors.gmof) | `Reprojection` |
| behind-camera | observed joints in front of their camera | `BehindCamera` |
| E_glob | the world joints of the paired bodies together (calibrated shot change) | `Glob` |
| pose prior | small joint rotations, hinge limits (priors.joint_limits) | `PosePrior` |
| shape prior | sliders inside their range, near the average body | `ShapePrior` |
| height prior | a plausible standing height | `HeightPrior` |
|  | (shape and height priors are added per shape row) | `ShapeRowPriors` |
| E_structure | bodies out of the set's occupied space (structure.py) | `Structure` |
| ground contact | the lowest joint on its support surface, no joint below it (support.py) | `Support` |
"""

from __future__ import annotations

import math

import torch

from services.humans import skeleton
from services.humans.body.so3 import rotmat_to_rotvec
from services.humans.fit import priors
from services.humans.fit.jacobians import structure_rows
from services.humans.fit.problem import Bodies, FitContext, Jacobians, Problem, Vars


Rows = list[tuple[torch.Tensor, torch.Tensor]]  # (residuals [C,n], Jacobian [C,n,n_par]) blocks


def camera_points(prob: Problem, joints: torch.Tensor) -> torch.Tensor:
    """Each observation's joints in its camera's coordinates [C,O,23,3]."""
    pts = joints[:, list(prob.layout.obs_body)]  # [C,O,23,3]
    return torch.einsum("cokd,coed->coke", pts, prob.R) + prob.t[:, :, None]


class Reprojection:
    """sum over joints of conf * GM(|pixel - keypoint| / person size) / reproj_unit^2, mean over the
    confidence, summed over observations."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx

    def _pixels(self, pc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        prob = self.ctx.prob
        z = pc[..., 2].clamp(min=self.ctx.cfg.min_depth_m)
        uv = pc[..., :2] / z[..., None]
        pix = torch.einsum("coke,cofe->cokf", uv, prob.K[..., :2, :2]) + prob.K[:, :, None, :2, 2]
        return pix, z

    def _residuals(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        pc = camera_points(self.ctx.prob, joints)
        pix, z = self._pixels(pc)
        e = (pix - self.ctx.prob.keypoints) / self.ctx.prob.scale[..., None, None]
        return e, (e * e).sum(-1), pc, z

    def errors(self, bodies: Bodies) -> torch.Tensor:
        """[C,O,23] joint errors / person size (unweighted, not robust)."""
        return self._residuals(bodies.joints)[1].sqrt()

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        prob, w = self.ctx.prob, self.ctx.cfg.weights
        _, sq, _, _ = self._residuals(bodies.joints)
        csum = prob.conf.sum(-1).clamp(min=1e-6)
        robust = priors.gmof(sq, w.reproj_gm_sigma) / w.reproj_unit**2
        return w.reproj * ((prob.conf * robust).sum(-1) / csum).sum(-1)

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        prob, w = self.ctx.prob, self.ctx.cfg.weights
        C, n_par = prob.n_components, jac.joints.shape[-1]
        e, sq, pc, z = self._residuals(bodies.joints)
        fx, fy = prob.K[..., 0, 0][..., None], prob.K[..., 1, 1][..., None]
        scale = prob.scale[..., None, None]
        irls = priors.gmof_irls_weight(sq, w.reproj_gm_sigma)
        weight = w.reproj * prob.conf * irls / (prob.conf.sum(-1, keepdim=True).clamp(min=1e-6) * w.reproj_unit**2)
        sw = weight.sqrt()[..., None]
        zeros = torch.zeros_like(z)
        duv = torch.stack(
            [torch.stack([fx / z, zeros, -fx * pc[..., 0] / z**2], -1), torch.stack([zeros, fy / z, -fy * pc[..., 1] / z**2], -1)], -2
        )  # [C,O,23,2,3] d pixels / d camera coords
        duv_dJ = torch.einsum("cokab,cobd->cokad", duv, prob.R)
        dJ_obs = jac.joints[:, list(prob.layout.obs_body)]  # [C,O,23,3,n_par]
        J = sw[..., None] / scale[..., None] * torch.einsum("cokad,cokdn->cokan", duv_dJ, dJ_obs)
        return [((sw * e).reshape(C, -1), J.reshape(C, -1, n_par))]


class BehindCamera:
    """behind_camera * sum of squared depths short of `min_depth_m`, over the observed joints."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx

    def _shortfall(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pc = camera_points(self.ctx.prob, joints)
        return torch.relu(self.ctx.cfg.min_depth_m - pc[..., 2]), pc

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        behind = self._shortfall(bodies.joints)[0] * (self.ctx.prob.conf > 0)
        return self.ctx.cfg.weights.behind_camera * (behind**2).sum((-1, -2))

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        prob, cfg = self.ctx.prob, self.ctx.cfg
        C, n_par = prob.n_components, jac.joints.shape[-1]
        shortfall, pc = self._shortfall(bodies.joints)
        active = ((pc[..., 2] < cfg.min_depth_m) & (prob.conf > 0)).to(pc.dtype)
        sb = math.sqrt(cfg.weights.behind_camera)
        dJ_obs = jac.joints[:, list(prob.layout.obs_body)]
        J = -sb * active[..., None] * torch.einsum("cod,cokdn->cokn", prob.R[:, :, 2], dJ_obs)
        return [((sb * shortfall * active).reshape(C, -1), J.reshape(C, -1, n_par))]


class Glob:
    """E_glob: glob * mean squared distance / glob_unit_m^2 between the world joints of each pair of
    bodies in `layout.glob_pairs` (one person seen across a calibrated shot change).

    With the problem's `glob_move` (mean mu, covariance S) the bodies may differ by a shared displacement D with
    the prior (D - mu)' S^-1 (D - mu). D minimised out in closed form: the joints' differences d_k about their mean
    d_bar as before, plus (d_bar - mu)' (glob_unit_m^2 / glob I + S)^-1 (d_bar - mu) (S = 0, mu = 0: plain E_glob)."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx
        if not ctx.glob_whitening:
            ctx.glob_whitening.append(self._whitenings())
        self._priors = ctx.glob_whitening[0]

    def _whitenings(self) -> list[tuple[torch.Tensor, torch.Tensor]] | None:
        """Per glob pair g: (mu [C,3], L' [C,3,3]) with L L' = (glob_unit_m^2 / glob I + S)^-1, once per fit and in
        double precision (a covariance of a few cm^2 beside glob_unit_m^2 / glob loses digits in float32); None
        without a move prior."""
        move, w = self.ctx.prob.glob_move, self.ctx.cfg.weights
        if move is None:
            return None
        eye = (w.glob_unit_m**2 / max(w.glob, 1e-12)) * torch.eye(3, dtype=torch.float64)
        mu, cov = move[0].double(), move[1].double()
        whiten = torch.linalg.cholesky(torch.linalg.inv(cov + eye)).transpose(-1, -2)
        return [(mu[:, g], whiten[:, g]) for g in range(mu.shape[1])]

    def _whiten(self, g: int, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor] | None:
        if self._priors is None:
            return None
        mu, whiten = self._priors[g]
        return mu.to(like), whiten.to(like)

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        w, j = self.ctx.cfg.weights, bodies.joints
        total = j.new_zeros(j.shape[0])
        for g, (a, b) in enumerate(self.ctx.prob.layout.glob_pairs):
            d, prior = j[:, a] - j[:, b], self._whiten(g, j)
            if prior is None:
                total = total + w.glob * (d**2).sum(-1).mean(-1) / w.glob_unit_m**2
                continue
            mean = d.mean(-2)
            r = torch.einsum("cij,cj->ci", prior[1], mean - prior[0])
            total = total + w.glob * ((d - mean[:, None]) ** 2).sum(-1).mean(-1) / w.glob_unit_m**2 + (r**2).sum(-1)
        return total

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        w, j, dJ = self.ctx.cfg.weights, bodies.joints, jac.joints
        C, n_par = j.shape[0], dJ.shape[-1]
        sg = math.sqrt(w.glob / skeleton.NUM_JOINTS) / w.glob_unit_m
        rows: Rows = []
        for g, (a, b) in enumerate(self.ctx.prob.layout.glob_pairs):
            d, dd, prior = j[:, a] - j[:, b], dJ[:, a] - dJ[:, b], self._whiten(g, j)
            if prior is None:
                rows.append(((sg * d).reshape(C, -1), (sg * dd).reshape(C, -1, n_par)))
                continue
            mean, dmean = d.mean(-2), dd.mean(-3)
            rows.append(((sg * (d - mean[:, None])).reshape(C, -1), (sg * (dd - dmean[:, None])).reshape(C, -1, n_par)))
            rows.append((torch.einsum("cij,cj->ci", prior[1], mean - prior[0]), torch.einsum("cij,cjn->cin", prior[1], dmean)))
        return rows


class PosePrior:
    """pose_l2 * |axis-angle - the problem's pose mean (0: rest)|^2 of every posed bone + limits * the hinge limits
    (priors.joint_limits)."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx

    def _offset(self, phi: torch.Tensor) -> torch.Tensor:
        mean = self.ctx.prob.pose_mean
        return phi if mean is None else phi - mean

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        w, prior = self.ctx.cfg.weights, self.ctx.cfg.prior
        phi = rotmat_to_rotvec(v.pose)  # [C,np,P,3]
        flat = phi.reshape(-1, *phi.shape[2:])
        off = self._offset(phi).reshape(flat.shape)
        e = w.pose_l2 * priors.pose_l2(off) + w.limits * priors.joint_limits(flat, self.ctx.model.hinges, prior.hinge_off_axis_weight)
        return e.reshape(phi.shape[0], -1).sum(-1)

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        if jac.phi is None:
            return []
        w, prior = self.ctx.cfg.weights, self.ctx.cfg.prior
        phi = rotmat_to_rotvec(v.pose)  # [C,np,P,3]
        C, n_par = phi.shape[0], jac.phi.shape[-1]
        sp = math.sqrt(w.pose_l2)
        rows = [((sp * self._offset(phi)).reshape(C, -1), (sp * jac.phi).reshape(C, -1, n_par))]
        return rows + priors.joint_limit_rows(phi, jac.phi, self.ctx.model.hinges, w.limits, prior.hinge_off_axis_weight)


class ShapePrior:
    """shape_bounds * squared distance of the sliders outside the model's range + shape_l2 * the
    non-height sliders' squared distance to the average body."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx

    def row_energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        """[C,ns] per shape row."""
        model, w = self.ctx.model, self.ctx.cfg.weights
        C = v.shape.shape[0]
        shape_flat = v.shape.reshape(-1, v.shape.shape[-1])
        hidx = model.shape_names.index("height") if "height" in model.shape_names else None
        e = w.shape_bounds * priors.shape_bounds(shape_flat, model.shape_range) + w.shape_l2 * priors.shape_l2(shape_flat, model.default_shape(1), hidx)
        return e.reshape(C, -1)

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        return self.row_energy(bodies, v).sum(-1)

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        if jac.shape is None:
            return []
        model, w = self.ctx.model, self.ctx.cfg.weights
        C, n_par = v.shape.shape[0], jac.shape.shape[-1]
        sbnd = math.sqrt(w.shape_bounds)
        beyond = priors.shape_outside(v.shape, model.shape_range)
        outside = (beyond != 0).to(v.shape.dtype)
        keep = [i for i, name in enumerate(model.shape_names) if name != "height"]
        sl2 = math.sqrt(w.shape_l2)
        average = model.default_shape(1).to(v.shape.dtype)[0, keep]
        return [
            ((sbnd * beyond).reshape(C, -1), (sbnd * outside[..., None] * jac.shape).reshape(C, -1, n_par)),
            ((sl2 * (v.shape[..., keep] - average)).reshape(C, -1), (sl2 * jac.shape[:, :, keep]).reshape(C, -1, n_par)),
        ]


class HeightPrior:
    """height * ((standing height - mean) / std)^2 (priors.height_prior)."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx

    def row_energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        """[C,ns] per shape row."""
        cfg = self.ctx.cfg
        return cfg.weights.height * priors.height_prior(bodies.height, cfg.prior)

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        return self.row_energy(bodies, v).sum(-1)

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        if jac.shape is None or jac.height is None:
            return []
        cfg = self.ctx.cfg
        sh = math.sqrt(cfg.weights.height) / cfg.prior.height_std_m
        return [(sh * (bodies.height - cfg.prior.height_mean_m), sh * torch.einsum("cps,cpsn->cpn", jac.height, jac.shape))]


class Structure:
    """E_structure: structure * GM(body vertices' opacity in the density grid) per body (structure.py).
    Its Jacobian row comes from reverse-mode autograd through the body model (jacobians.structure_rows)."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx

    def body_energy(self, vertices: torch.Tensor) -> torch.Tensor:
        """[C,nb] from world vertices [C,nb,S,3]."""
        C, nb = vertices.shape[:2]
        assert self.ctx.prob.structure is not None
        return self.ctx.cfg.weights.structure * self.ctx.prob.structure.energy(vertices.reshape(C * nb, -1, 3)).reshape(C, nb)

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        assert bodies.vertices is not None
        return self.body_energy(bodies.vertices).sum(-1)

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        assert bodies.vertices is not None
        with torch.no_grad():
            clear = not bool(self.body_energy(bodies.vertices).any())
        if clear:  # no vertex in matter: the rows structure_rows would build are 0 (its forward is skipped too)
            C, nb = bodies.vertices.shape[:2]
            return [(v.transl.new_zeros(C, nb), v.transl.new_zeros(C, nb, jac.joints.shape[-1]))]
        return [structure_rows(self.ctx, v, jac.free, self.body_energy)]


class Support:
    """Ground contact: support * GM(gap of the lowest joint above the support below it) / support_unit^2
    for the bodies in contact (`prob.contact`, those whose feet are seen; standing or sitting the lowest
    joint is a foot's, held `prob.clearance` above the surface; lying a hip's or a hand's), + support_penetration * the
    squared depth / support_unit^2 of every joint below its support. The support heights are read at
    the current joints and held fixed (piecewise constant), so a row's Jacobian is up . dJoint."""

    def __init__(self, ctx: FitContext) -> None:
        self.ctx = ctx
        assert ctx.prob.support is not None
        self.surfaces = ctx.prob.support
        self.up = torch.as_tensor(self.surfaces.up, dtype=ctx.prob.K.dtype)

    def _gaps(self, joints: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Gap of every joint above its support [C,nb,23] and the index of each body's contact joint [C,nb]: its
        lowest, or for a seated body (`prob.seated`) its lower hip."""
        below = torch.as_tensor(self.surfaces.below(joints.detach().double().numpy()), dtype=joints.dtype)
        gap = joints @ self.up - below
        low = gap.argmin(-1)
        if self.ctx.prob.seated is not None:
            hips = torch.as_tensor(skeleton.HIPS)  # what rests on a seat
            low = torch.where(self.ctx.prob.seated > 0, hips[gap[..., hips].argmin(-1)], low)
        return gap, low

    def _contact(self, gap: torch.Tensor, low: torch.Tensor) -> torch.Tensor:
        """The contact joint's gap above its clearance (the sole's, or the seat's), for the bodies in contact [C,nb]."""
        p = self.ctx.prob
        clearance = p.clearance if p.seated is None else p.clearance + (p.seat_clearance - p.clearance) * p.seated
        return (gap.gather(-1, low[..., None])[..., 0] - clearance) * p.contact

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        w = self.ctx.cfg.weights
        gap, low = self._gaps(bodies.joints)
        contact = w.support * priors.gmof(self._contact(gap, low) ** 2, w.support_sigma_m) / w.support_unit_m**2
        sunk = w.support_penetration * (torch.relu(-gap) / w.support_unit_m) ** 2
        return contact.sum(-1) + sunk.sum((-1, -2))

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        w = self.ctx.cfg.weights
        C, n_par = bodies.joints.shape[0], jac.joints.shape[-1]
        gap, low = self._gaps(bodies.joints)
        dh = torch.einsum("d,cbkdn->cbkn", self.up, jac.joints)  # [C,nb,23,n_par] d height / d parameters
        g = self._contact(gap, low)
        sw = (w.support * priors.gmof_irls_weight(g**2, w.support_sigma_m)).sqrt() / w.support_unit_m * self.ctx.prob.contact
        d_low = dh.gather(2, low[..., None, None].expand(-1, -1, 1, n_par))[:, :, 0]
        sp = math.sqrt(w.support_penetration) / w.support_unit_m
        sunk = (gap < 0).to(gap.dtype)
        return [((sw * g).reshape(C, -1), (sw[..., None] * d_low).reshape(C, -1, n_par)),
                ((sp * sunk * gap).reshape(C, -1), (sp * sunk[..., None] * dh).reshape(C, -1, n_par))]


class ShapeRowPriors:
    """ShapePrior and HeightPrior together: their energies added per shape row, then summed per component
    (the order the fitter has always summed them in, which keeps fits bit-identical); their rows stacked."""

    def __init__(self, ctx: FitContext) -> None:
        self.parts = (ShapePrior(ctx), HeightPrior(ctx))

    def energy(self, bodies: Bodies, v: Vars) -> torch.Tensor:
        shape, height = (part.row_energy(bodies, v) for part in self.parts)
        return (shape + height).sum(-1)

    def rows(self, bodies: Bodies, v: Vars, jac: Jacobians) -> Rows:
        return [row for part in self.parts for row in part.rows(bodies, v, jac)]


Term = Reprojection | BehindCamera | Glob | PosePrior | ShapeRowPriors | Structure | Support


def energy_terms(ctx: FitContext, with_structure: bool) -> list[Term]:
    """The terms of the problem, in the order their energies are summed and their rows stacked."""
    terms: list[Term] = [Reprojection(ctx), BehindCamera(ctx), Glob(ctx), PosePrior(ctx)]
    if not ctx.prob.shape_fixed:
        terms.append(ShapeRowPriors(ctx))
    if with_structure and ctx.prob.structure is not None and ctx.cfg.weights.structure > 0:
        terms.append(Structure(ctx))
    if ctx.prob.support is not None and ctx.cfg.weights.support > 0:
        terms.append(Support(ctx))
    return terms
