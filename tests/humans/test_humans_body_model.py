"""AnnyBody: exact against anny's own forward, analytic Jacobian, hinge directions, clear SMPL errors."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
import torch

from services.humans.fit import priors
from services.humans import skeleton
from services.humans.body.interface import BodyParams
from services.humans.body.smpl import SmplBody
from services.humans.body.so3 import rotvec_to_rotmat
from shared.errors import InputError, StageNotAvailable


def test_matches_anny_reference(body):
    import anny
    import roma

    m = body.reference_anny()
    g = torch.Generator().manual_seed(0)
    p = body.zero_params(3)
    p.pose = 0.4 * torch.randn(3, body.num_pose, 3, generator=g)
    p.shape = torch.rand(3, 6, generator=g)
    out = body(p, vertices="full")
    delta = torch.eye(4).repeat(3, m.bone_count, 1, 1)
    delta[:, body._pose_bone_idx, :3, :3] = roma.rotvec_to_rotmat(p.pose)
    ref = m(delta, p.shape)
    ref_joints = anny.KeypointsRegressor.coco(m, labels=list(skeleton.JOINT_NAMES))(ref)
    assert (out.joints - ref_joints).abs().max() < 1e-5
    assert (out.vertices - ref["vertices"]).abs().max() < 1e-5
    rest = ref["rest_vertices"][..., 2]
    assert torch.allclose(out.height, rest.max(1).values - rest.min(1).values, atol=1e-5)
    subset = body(p, vertices="subset").vertices
    assert (subset - out.vertices[:, body._subset_idx]).abs().max() < 1e-5


def test_global_transform_and_canonical_frame(body):
    p = body.zero_params(1)
    j0 = body(p).joints[0]
    # anny: Z up, the body faces -Y, the person's left is +X.
    assert j0[skeleton.JOINT_INDEX["nose"], 2] > j0[skeleton.JOINT_INDEX["left_ankle"], 2] + 1.2
    assert j0[skeleton.JOINT_INDEX["left_shoulder"], 0] > 0 > j0[skeleton.JOINT_INDEX["right_shoulder"], 0]
    p.orient = torch.tensor([[0.0, 0.0, 0.7]])
    p.transl = torch.tensor([[1.0, 2.0, 3.0]])
    j1 = body(p).joints[0]
    R = rotvec_to_rotmat(p.orient)[0]
    assert torch.allclose(j1, j0 @ R.T + p.transl, atol=1e-5)


def test_analytic_pose_jacobian(body):
    g = torch.Generator().manual_seed(1)
    pose = rotvec_to_rotmat(0.4 * torch.randn(2, body.num_pose, 3, generator=g))
    state = body.shape_state(torch.rand(2, 6, generator=g))
    analytic = body.posed_terms(state, pose).pose_jacobian()
    d = torch.zeros(2, body.num_pose, 3)
    numeric = torch.autograd.functional.jacobian(lambda x: body.posed_terms(state, rotvec_to_rotmat(x) @ pose).joints, d)
    numeric = torch.stack([numeric[b, :, :, b] for b in range(2)])
    assert (numeric - analytic).abs().max() < 1e-4


def test_hinges_bend_the_right_way(body):
    """A positive flexion closes the joint's interior angle; knees swing the foot back, elbows the hand forward."""
    j = skeleton.JOINT_INDEX

    def interior(joints, name):
        side = name.split("_")[0]
        top, mid, end = (f"{side}_hip", f"{side}_knee", f"{side}_ankle") if "knee" in name else (f"{side}_shoulder", f"{side}_elbow", f"{side}_wrist")
        a, b = joints[j[top]] - joints[j[mid]], joints[j[end]] - joints[j[mid]]
        return float(torch.arccos((a @ b) / (a.norm() * b.norm()))), j[end]

    rest = body(body.zero_params(1)).joints[0]
    for h in body.hinges:
        p = body.zero_params(1)
        p.pose[0, h.pose_index] = 1.0 * torch.tensor(h.axis)
        bent = body(p).joints[0]
        before, end = interior(rest, h.name)
        after, _ = interior(bent, h.name)
        assert after < before - 0.5, h.name
        moved_y = float(bent[end, 1] - rest[end, 1])
        assert (moved_y > 0.1) if "knee" in h.name else (moved_y < -0.03), h.name


def test_height_follows_the_slider(body):
    heights = body.shape_state(body.shape_for_height(np.array([1.5, 1.7, 1.9]))).height
    assert torch.allclose(heights, torch.tensor([1.5, 1.7, 1.9]), atol=0.01)
    assert priors.shape_bounds(torch.tensor([[0.5, 1.2, -0.1, 0.5, 0.5, 0.5]]), body.shape_range).item() == pytest.approx(0.05)


def test_smpl_needs_its_files_then_smplx(tmp_path):
    from tests.humans.test_smpl_model import smpl_layout_arrays

    with pytest.raises(InputError, match="not found"):
        SmplBody(tmp_path / "missing.npz")
    with pytest.raises(InputError, match="no SMPL_NEUTRAL.npz or .pkl"):
        SmplBody(tmp_path)
    np.savez(tmp_path / "model.npz", **smpl_layout_arrays())
    if importlib.util.find_spec("smplx") is not None:
        assert SmplBody(tmp_path / "model.npz").num_shape > 0
    else:  # valid files: what is missing then is the package, a typed StageNotAvailable
        with pytest.raises(StageNotAvailable, match="smplx"):
            SmplBody(tmp_path / "model.npz")


def test_params_helpers(body):
    p = BodyParams.cat([body.zero_params(1), body.zero_params(2)])
    assert p.batch_size == 3 and p.index([0, 2]).batch_size == 2
    assert set(p.to_numpy()) == {"pose", "orient", "transl", "shape"}


def test_fast_target_readers_match_annys_own(tmp_path):
    """anny's first build reads its targets through `_fast_target_readers`: the same offsets, bit for bit, as anny's
    per-line readers, the last line of a repeated vertex id winning."""
    pytest.importorskip("anny")
    import gzip
    from pathlib import Path

    import roma
    from anny.models import facial_actions, full_model

    from services.humans.body.anny import _fast_target_readers

    world = roma.Linear(0.1 * roma.euler_to_rotmat("X", [90], degrees=True, dtype=torch.float64))[None]
    targets = sorted((Path(full_model.__file__).parents[1] / "data/mpfb2/targets").rglob("*.target.gz"))
    repeated = tmp_path / "repeated.target.gz"
    with gzip.open(repeated, "wt") as fh:
        fh.write("3 .5 -1e-3 2\n7 0 0 -0\n3 -.25 1 0.125\n")
    plain = tmp_path / "plain.target"
    plain.write_text("# a comment\n\n5 1 2 3\n2 -0.5 0 .75\n")
    old_gz, old_plain = full_model.load_blend_shape, facial_actions.load_plain_target
    with _fast_target_readers():
        assert full_model.load_blend_shape is not old_gz and facial_actions.load_plain_target is not old_plain
        for path in [repeated, *targets[:: max(1, len(targets) // 6)]]:
            new = full_model.load_blend_shape(path, 19158, world, torch.float64)
            ref = old_gz(path, 19158, world, torch.float64)
            assert torch.equal(new, ref) and torch.equal(new.signbit(), ref.signbit()), path
        new = facial_actions.load_plain_target(plain, 10, world, torch.float64)
        assert torch.equal(new, old_plain(plain, 10, world, torch.float64))
    assert full_model.load_blend_shape is old_gz and facial_actions.load_plain_target is old_plain
