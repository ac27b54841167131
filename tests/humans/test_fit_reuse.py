"""What a fit reuses or skips, with the same result: the last free shape's state, and E_structure's backward pass
where no vertex is in matter."""

from __future__ import annotations

import numpy as np
import torch

from evaluation.humans.synthetic import look_at_camera as look_at
from evaluation.humans.synthetic import person_from_joints, random_bodies
from services.humans.body.so3 import rotvec_to_rotmat
from services.humans.fit import solvers
from services.humans.fit.config import FitConfig, FitStage, FitWeights
from services.humans.fit.forward import bodies_at
from services.humans.fit.jacobians import structure_rows
from services.humans.fit.problem import SINGLE, FitContext, Problem, Vars
from services.humans.fit.structure import StructureTerm
from services.humans.fit.terms import Structure
from shared.geometry.density_grid import DensityGrid


def _problem(body, lift: float, structure: StructureTerm | None = None, shape_fixed: bool = True) -> Problem:
    truth = random_bodies(body, 1, seed=7, spread=0.0)
    truth.pose = 0.3 * truth.pose
    out = body.forward(truth, vertices="full")
    truth.transl[:, 2] += lift - float(out.vertices[0, :, 2].min())  # soles `lift` above z = 0
    cam = look_at([0.4, -4.5, 1.5], [0.0, 0.0, 0.9])
    person = person_from_joints(cam, body(truth).joints.double().numpy()[0])
    k, c = np.asarray(person.joints)[None, None], np.asarray(person.confidence)[None, None]
    return Problem.build(SINGLE, [[cam]], k, c, np.array([[person.scale()]]),
                         rotvec_to_rotmat(truth.orient).double().numpy()[:, None], truth.transl.double().numpy()[:, None] + 0.05,
                         truth.shape[:, None], body.num_pose, pose=truth.pose.double().numpy()[:, None], dtype=body.dtype,
                         shape_fixed=shape_fixed, structure=structure)


def _floor() -> StructureTerm:
    grid = DensityGrid.from_box(np.array([-2.0, -2.0, -0.5]), np.array([2.0, 2.0, 2.5]), 0.05)
    z = grid.voxel_centers_world()[:, 2].reshape(grid.sigma.shape)
    return StructureTerm(DensityGrid.create(np.where(z < 0.0, 200.0, 0.0).astype(np.float32), grid.world_to_grid))


def test_structure_rows_skip_autograd_only_where_no_vertex_is_in_matter(body, monkeypatch):
    cfg = FitConfig(weights=FitWeights(structure=1.0), stages=(FitStage(iters=1),))
    grad = torch.autograd.grad
    calls = []
    monkeypatch.setattr(torch.autograd, "grad", lambda *a, **k: calls.append(1) or grad(*a, **k))
    rows = {}
    for lift in (0.5, -0.05):  # half a metre above the floor, then sunk 5 cm into it
        prob = _problem(body, lift, _floor())
        ctx = FitContext(body, prob, cfg, body.shape_state(prob.shape[:, 0]))
        v = Vars(prob.orient, prob.transl, rotvec_to_rotmat(prob.pose), prob.shape)
        ev = solvers.evaluate(ctx, v, True)
        r, J = solvers.linearize(ctx, v, cfg.stages[0], ev, True, {})
        rows[lift] = (r[:, -1], J[:, -1], len(calls))
    r, J, n = rows[0.5]
    assert n == 0 and not r.any() and not J.any()  # energy 0 and its gradient 0: no backward pass
    prob = _problem(body, 0.5, _floor())
    ctx = FitContext(body, prob, cfg, body.shape_state(prob.shape[:, 0]))
    v = Vars(prob.orient, prob.transl, rotvec_to_rotmat(prob.pose), prob.shape)
    full_r, full_J = structure_rows(ctx, v, ("root", "pose", "shape"), Structure(ctx).body_energy)
    assert torch.equal(full_r, r[:, None]) and torch.equal(full_J[:, 0], J)  # the same rows, shapes and dtype
    # The skip is exact: plain autograd through the body model gives a zero gradient above the floor, not sunk in it.
    for lift, clear in ((0.5, True), (-0.05, False)):
        prob = _problem(body, lift, _floor())
        ctx = FitContext(body, prob, cfg, body.shape_state(prob.shape[:, 0]))
        transl, pose = prob.transl.clone().requires_grad_(True), rotvec_to_rotmat(prob.pose).requires_grad_(True)
        energy = Structure(ctx).body_energy(bodies_at(ctx, Vars(prob.orient, transl, pose, prob.shape), True).vertices)
        grads = torch.autograd.grad(energy.sum(), (transl, pose))
        assert all(bool(g.any()) != clear for g in grads), lift
    r, J, n = rows[-0.05]
    assert n == 1 and float(r[0]) > 0 and bool(J.any())


def test_a_free_shape_state_is_reused_while_the_sliders_are_equal(body, monkeypatch):
    """A root-only stage then a full one with the shape free: the same fit, bit for bit, with fewer shape states."""
    cfg = FitConfig(stages=(FitStage(iters=4, free=("root",)), FitStage(iters=4)))
    prob = _problem(body, 0.0, shape_fixed=False)
    calls = []
    state = body.shape_state
    monkeypatch.setattr(body, "shape_state", lambda s: calls.append(1) or state(s))
    reused = solvers.fit(body, prob, cfg)
    n_reused = len(calls)
    monkeypatch.setattr(FitContext, "shape_state", lambda self, s: self.model.shape_state(s))
    fresh = solvers.fit(body, prob, cfg)
    assert len(calls) - n_reused > n_reused + 4  # every root-only step re-made the same state
    for a, b in [(reused.params.pose, fresh.params.pose), (reused.params.transl, fresh.params.transl),
                 (reused.params.shape, fresh.params.shape), (reused.energy, fresh.energy)]:
        assert torch.equal(a, b)
