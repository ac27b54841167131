"""Contextual monocular fitting, and E_structure pushing a body out of occupied space."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from evaluation.humans.synthetic import look_at_camera as look_at, person_from_joints, random_bodies
from evaluation.humans import metrics
from services.humans.fit.config import FitStage, FitWeights, MonocularConfig, StructureConfig
from services.humans.fit.monocular import fit_monocular
from services.humans.fit.structure import StructureTerm
from shared.geometry.density_grid import DensityGrid, trilinear
from shared.errors import InputError


def test_monocular_with_camera_and_shape(body):
    truth = random_bodies(body, 2, seed=5, spread=0.5)
    joints = body(truth).joints.double().numpy()
    cam = look_at([0.5, -4.0, 1.3], [0.0, 0.0, 0.9])
    people = [person_from_joints(cam, j) for j in joints]
    fit = fit_monocular(body, [cam, cam], people, truth.shape)
    assert fit.frame == "world"
    assert np.all(fit.reproj_px < 5.0)
    # One view: depth is only as good as the known shape, limbs can flip along the viewing ray, and
    # the default pose prior (tuned on real detections) is strong. With a weak prior the 2D must be
    # explained almost exactly.
    assert np.all(metrics.pa_mpjpe(fit.joints, joints) < 0.09)
    assert np.all(metrics.mpjpe(fit.joints, joints) < 0.15)
    weak = MonocularConfig().fit.model_copy(update={"weights": FitWeights(), "stages": (FitStage(iters=5, free=("root",)), FitStage(iters=40))})
    close = fit_monocular(body, [cam, cam], people, truth.shape, MonocularConfig(fit=weak))
    assert np.all(close.reproj_px < 0.5)
    assert np.all(metrics.pa_mpjpe(close.joints, joints) < 0.06)
    ablated = fit_monocular(body, [cam, cam], people, None, MonocularConfig.ablation("no_context"))
    assert ablated.frame == "camera" and np.all(ablated.reproj_px < 5.0)
    with pytest.raises(ValueError):
        fit_monocular(body, [cam], people[:1], None)


def test_trilinear_sampler():
    vol = torch.arange(2 * 3 * 4, dtype=torch.float32).reshape(2, 3, 4)
    pts = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [0.5, 1.0, 2.0], [0.0, 0.5, 0.25], [-1.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    out = trilinear(vol, pts)
    expect = [0.0, 23.0, 0.5 * (vol[0, 1, 2] + vol[1, 1, 2]), 0.75 * 0.5 * (vol[0, 0, 0] + vol[0, 1, 0]) + 0.25 * 0.5 * (vol[0, 0, 1] + vol[0, 1, 1]), 0.0, 0.0]
    assert torch.allclose(out, torch.tensor(expect, dtype=torch.float32))


def test_density_grid_files(tmp_path):
    grid = DensityGrid.from_box(np.zeros(3), np.ones(3), 0.25)
    path = tmp_path / "density_grid.npz"
    grid.save(path)
    back = DensityGrid.load(path)
    assert back.sigma.shape == (5, 5, 5) and np.allclose(back.grid_to_world, grid.grid_to_world)
    np.savez(tmp_path / "bad.npz", sigma=np.zeros((4, 4)))
    for bad in (tmp_path / "bad.npz", tmp_path / "missing.npz"):
        with pytest.raises(InputError):
            DensityGrid.load(bad)
    (tmp_path / "junk.npz").write_text("junk")
    with pytest.raises(InputError):
        DensityGrid.load(tmp_path / "junk.npz")


def test_structure_pushes_body_out_of_an_occupied_box(body):
    """A sofa behind the person overlaps the body's back: E_structure moves the body out of it."""
    truth = body.zero_params(1)
    truth.transl = torch.tensor([[0.0, 0.0, 0.95]])
    truth.orient = torch.tensor([[0.0, 0.0, 0.2]])
    joints = body(truth).joints[0].double().numpy()
    cam = look_at([0.3, -4.0, 1.0], [0.0, 0.0, 0.9])
    free = DensityGrid.from_box(np.array([-1.5, -1.5, -0.2]), np.array([1.5, 1.5, 2.2]), 0.04)
    c = free.voxel_centers_world().reshape(*free.sigma.shape, 3)
    box = (np.abs(c[..., 0]) < 0.6) & (c[..., 1] > 0.0) & (c[..., 1] < 0.8) & (c[..., 2] > 0.0) & (c[..., 2] < 1.0)
    term = StructureTerm(DensityGrid.create(np.where(box, 200.0, 0.0), free.world_to_grid), StructureConfig())
    start = int(term.inside_count(body(truth, "subset").vertices)[0])
    assert start > 100
    person = person_from_joints(cam, joints)
    plain = fit_monocular(body, [cam], [person], truth.shape, MonocularConfig(use_structure=False), structure=term, init=truth)
    pushed = fit_monocular(body, [cam], [person], truth.shape, MonocularConfig(), structure=term, init=truth)
    # The control fit, E_structure off, stays in the sofa: counted with the same term.
    assert plain.structure_inside is None
    assert int(term.inside_count(body(plain.params, "subset").vertices)[0]) > 0.8 * start
    assert pushed.structure_inside[0] < 0.1 * start
    assert pushed.reproj_px[0] < 5.0
    assert pushed.params.transl[0, 1] < truth.transl[0, 1] - 0.05  # moved towards the camera, off the sofa


def test_monocular_full_fit_headings_keeps_lowest_energy(body):
    truth = random_bodies(body, 2, seed=7, spread=0.5)
    joints = body(truth).joints.double().numpy()
    cam = look_at([0.5, -4.0, 1.3], [0.0, 0.0, 0.9])
    people = [person_from_joints(cam, j) for j in joints]
    one = fit_monocular(body, [cam, cam], people, truth.shape, MonocularConfig(use_structure=False))
    three = fit_monocular(body, [cam, cam], people, truth.shape, MonocularConfig(use_structure=False, full_fit_headings=3))
    assert three.joints.shape == one.joints.shape and three.params.batch_size == 2
    # The best of three full fits (the root-only favourite among them) is never worse in energy.
    assert np.all(three.energy <= one.energy + 1e-4)
    assert np.all(three.reproj_px < 5.0)


def test_a_body_turned_round_for_the_labelling_check_stays_upright(body):
    """The mirrored-labelling check refits the labels as detected from the mirrored fit turned round: about
    gravity's up, or the body's own spine where the world has none. A body turned about a pitched camera's image up
    would lean by twice the pitch (review finding: 50 deg on a camera pitched 25 deg)."""
    from services.humans.fit.monocular import _turned_round
    from services.humans.skeleton import HIPS, SHOULDERS

    params = body.zero_params(1)
    with torch.no_grad():
        joints = body(params).joints[0].double().numpy()
    spine = joints[list(SHOULDERS)].mean(0) - joints[list(HIPS)].mean(0)
    spine /= np.linalg.norm(spine)
    for vertical in (spine, None):
        turned = _turned_round(body, params, joints, vertical)
        with torch.no_grad():
            after = body(turned.to(body.dtype)).joints[0].double().numpy()
        new_spine = after[list(SHOULDERS)].mean(0) - after[list(HIPS)].mean(0)
        lean = np.degrees(np.arccos(np.clip(new_spine @ spine / np.linalg.norm(new_spine), -1, 1)))
        assert lean < 1.0, lean
        np.testing.assert_allclose(after[list(HIPS)].mean(0), joints[list(HIPS)].mean(0), atol=1e-3)
        facing = np.cross(joints[HIPS[0]] - joints[HIPS[1]], spine)  # turned round: the hips' axis reversed
        assert np.dot(np.cross(after[HIPS[0]] - after[HIPS[1]], spine), facing) < 0
