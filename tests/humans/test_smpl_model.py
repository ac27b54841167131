"""SmplBody: loader and adapter plumbing on a generated SMPL-layout model file.

The model here is NOT SMPL (whose files are licence-gated): arrays with SMPL's shapes and kinematic
tree, vertices clustered around T-pose joint positions so that left/up/forward make sense. These
tests check loading, validation, the mapping onto the skeleton, frames, gradients and the fitter's
interface; they say nothing about SMPL's accuracy.
"""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import scipy.sparse
import torch

from services.humans.fit import priors
from services.humans import skeleton
from services.humans.fit.init import canonical_frame
from services.humans.fit.config import FitConfig, FitStage, FitWeights, MonocularConfig
from services.humans.fit.problem import Layout, Problem
from services.humans.fit.solvers import fit
from services.humans.body.smpl import SMPL_JOINT_NAMES, SmplBody, SmplConfig, load_smpl_arrays
from services.humans.body.so3 import rotvec_to_rotmat
from services.humans.config import HumansStageConfig
from services.humans.fit.monocular import fit_monocular
from services.humans.stage import build_body_model
from evaluation.humans.synthetic import look_at_camera, person_from_joints
from shared.errors import InputError

V = 6890
SMPL_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21]
# SMPL's frame: Y up, facing +Z, the person's left +X. Rough T-pose joint positions (pelvis at 0).
T_POSE = {
    "pelvis": (0, 0, 0), "left_hip": (0.09, -0.08, 0), "right_hip": (-0.09, -0.08, 0), "spine1": (0, 0.1, 0),
    "left_knee": (0.1, -0.48, 0), "right_knee": (-0.1, -0.48, 0), "spine2": (0, 0.22, 0),
    "left_ankle": (0.1, -0.88, -0.02), "right_ankle": (-0.1, -0.88, -0.02), "spine3": (0, 0.3, 0),
    "left_foot": (0.1, -0.93, 0.1), "right_foot": (-0.1, -0.93, 0.1), "neck": (0, 0.5, 0),
    "left_collar": (0.07, 0.42, 0), "right_collar": (-0.07, 0.42, 0), "head": (0, 0.62, 0.02),
    "left_shoulder": (0.18, 0.44, 0), "right_shoulder": (-0.18, 0.44, 0), "left_elbow": (0.45, 0.44, 0),
    "right_elbow": (-0.45, 0.44, 0), "left_wrist": (0.7, 0.44, 0), "right_wrist": (-0.7, 0.44, 0),
    "left_hand": (0.78, 0.44, 0), "right_hand": (-0.78, 0.44, 0),
}
# smplx's keypoint vertices, put in the cluster of the joint they sit near.
KEYPOINT_CLUSTER = {332: "head", 6260: "head", 2800: "head", 4071: "head", 583: "head", 3216: "left_foot",
                    3226: "left_foot", 3387: "left_ankle", 6617: "right_foot", 6624: "right_foot", 6787: "right_ankle"}
# smplx's SMPL output joints for the skeleton (24.. are its vertex keypoints: nose, reye, leye, rear, lear,
# LBigToe, LSmallToe, LHeel, RBigToe, RSmallToe, RHeel), written independently of the adapter's table.
SMPLX_JOINT_OF_SKELETON = (24, 26, 25, 28, 27, 16, 17, 18, 19, 20, 21, 1, 2, 4, 5, 7, 8, 29, 32, 30, 33, 31, 34)


def smpl_layout_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    joints = np.array([T_POSE[n] for n in SMPL_JOINT_NAMES], dtype=np.float64)
    cluster = np.arange(V) % 24
    for vid, name in KEYPOINT_CLUSTER.items():
        cluster[vid] = SMPL_JOINT_NAMES.index(name)
    v_template = joints[cluster] + rng.normal(0, 0.03, (V, 3))
    j_regressor = np.zeros((24, V))
    j_regressor[cluster, np.arange(V)] = 1.0
    j_regressor /= j_regressor.sum(1, keepdims=True)
    weights = np.zeros((V, 24))
    mix = rng.uniform(0.6, 1.0, V)
    weights[np.arange(V), cluster] = mix
    parent = np.array([max(SMPL_PARENTS[c], 0) for c in cluster])
    weights[np.arange(V), parent] += 1 - mix
    shapedirs = rng.normal(0, 0.004, (V, 3, 10))
    shapedirs[:, :, 0] += 0.03 * v_template  # beta0 scales the body, as SMPL's first component roughly does
    kintree = np.array([[2**32 - 1] + SMPL_PARENTS[1:], list(range(24))], dtype=np.uint32)
    return {
        "v_template": v_template, "shapedirs": shapedirs, "posedirs": rng.normal(0, 1e-3, (V, 3, 207)),
        "J_regressor": j_regressor, "weights": weights, "kintree_table": kintree,
        "f": rng.integers(0, V, (13776, 3)).astype(np.uint32),
    }


@pytest.fixture(scope="module")
def smplx():
    return pytest.importorskip("smplx")


@pytest.fixture(scope="module")
def model_files(smplx, tmp_path_factory):
    root = tmp_path_factory.mktemp("smpl_layout")
    arrays = smpl_layout_arrays()
    np.savez(root / "model.npz", **arrays)
    pkl = dict(arrays, J_regressor=scipy.sparse.csc_matrix(arrays["J_regressor"]))  # as SMPL's own .pkl files
    (root / "SMPL_NEUTRAL.pkl").write_bytes(pickle.dumps(pkl, protocol=2))
    return {"root": root, "npz": root / "model.npz", "pkl": root / "SMPL_NEUTRAL.pkl", "arrays": arrays}


@pytest.fixture(scope="module")
def smpl(model_files):
    return SmplBody(model_files["npz"])


def random_params(model: SmplBody, n: int, seed: int):
    g = torch.Generator().manual_seed(seed)
    p = model.zero_params(n)
    p.pose = 0.3 * torch.randn(n, model.num_pose, 3, generator=g)
    p.orient = torch.randn(n, 3, generator=g)
    p.transl = torch.randn(n, 3, generator=g)
    p.shape = torch.randn(n, model.num_shape, generator=g)
    return p


def test_npz_pkl_and_folder_load_the_same_model(model_files, smpl):
    p = random_params(smpl, 2, 0)
    ref = smpl(p, "full")
    for path in (model_files["pkl"], model_files["root"]):
        other = SmplBody(path)(p, "full")
        assert torch.equal(other.joints, ref.joints) and torch.equal(other.vertices, ref.vertices)


def test_shapes(smpl):
    p = random_params(smpl, 3, 1)
    assert smpl.num_pose == 17 and smpl.num_shape == 10 and smpl.faces.shape == (13776, 3)
    assert smpl(p).joints.shape == (3, skeleton.NUM_JOINTS, 3) and smpl(p).vertices is None
    assert smpl(p, "full").vertices.shape == (3, V, 3)
    assert smpl(p, "subset").vertices.shape == (3, smpl.subset_size, 3) and 100 < smpl.subset_size < V
    assert smpl(p).height.shape == (3,)


def test_matches_smplx_own_layer(smplx, model_files, smpl):
    """Same joints and vertices as smplx.SMPL on the same arrays, up to the pelvis-centred canonical frame."""
    arrays = model_files["arrays"]
    layer = smplx.SMPL(str(model_files["npz"]), data_struct=smplx.utils.Struct(**arrays), num_betas=10)
    p = random_params(smpl, 2, 2)
    p.orient.zero_()
    p.transl.zero_()
    body_pose = torch.zeros(2, 23, 3)
    for k, name in enumerate(smpl.pose_names):
        body_pose[:, SMPL_JOINT_NAMES.index(name) - 1] = p.pose[:, k]
    out = layer(betas=p.shape, body_pose=body_pose.reshape(2, -1), global_orient=torch.zeros(2, 3), transl=torch.zeros(2, 3))
    to_canonical = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
    pelvis = out.joints[:, :1]
    ours = smpl(p, "full")
    expect_joints = (out.joints[:, list(SMPLX_JOINT_OF_SKELETON)] - pelvis) @ to_canonical.T
    assert torch.allclose(ours.joints, expect_joints, atol=1e-5)
    assert torch.allclose(ours.vertices, (out.vertices - pelvis) @ to_canonical.T, atol=1e-5)
    # Joints-only and subset evaluations skin only the vertices they need: the same numbers.
    assert torch.allclose(smpl(p).joints, expect_joints, atol=1e-5)
    subset = smpl(p, "subset")
    assert torch.allclose(subset.joints, expect_joints, atol=1e-5)
    assert torch.allclose(subset.vertices, ours.vertices[:, smpl._subset_idx], atol=1e-6)


def test_smpl_parameters_pose_smplx_own_layer_like_our_body_in_that_frame(smplx, model_files, smpl):
    """The release export's SMPL parameters, fed to smplx.SMPL, give our world mesh in the camera frame."""
    arrays = model_files["arrays"]
    layer = smplx.SMPL(str(model_files["npz"]), data_struct=smplx.utils.Struct(**arrays), num_betas=10)
    p = random_params(smpl, 2, 5)
    R = rotvec_to_rotmat(torch.tensor([[0.3, -1.2, 0.5]]))[0]
    t = torch.tensor([0.2, -0.4, 3.0])
    out = layer(**smpl.smpl_parameters(p, R, t))
    assert torch.allclose(out.vertices, smpl(p, "full").vertices @ R.T + t, atol=1e-5)


def test_the_release_export_writes_an_smpl_block(smplx, model_files, smpl):
    from services.humans.cameras import Camera
    from services.humans.exports import body_fit_entry
    from shared.contracts.humans import BodyParameters, PersonFit

    p = random_params(smpl, 1, 6)
    fit = PersonFit.model_construct(track_id=2, method="monocular", params=BodyParameters(
        orient=p.orient[0].tolist(), transl=p.transl[0].tolist(), pose=p.pose[0].tolist(), shape=p.shape[0].tolist()))
    R = rotvec_to_rotmat(torch.tensor([[-0.2, 0.4, 1.1]]))[0].double().numpy()
    cam = Camera(np.eye(3), R, np.array([0.1, 0.0, 2.0]), 640, 480)
    block, entry = body_fit_entry(fit, cam, smpl)
    assert block == "smpl" and len(entry["body_pose"]) == 69 and len(entry["betas"]) == 10 and entry["track_id"] == 2
    layer = smplx.SMPL(str(model_files["npz"]), data_struct=smplx.utils.Struct(**model_files["arrays"]), num_betas=10)
    out = layer(**{k: torch.tensor([entry[src]], dtype=torch.float32) for k, src in
                   (("global_orient", "global_orient"), ("body_pose", "body_pose"), ("betas", "betas"), ("transl", "camera_translation"))})
    world = smpl(p, "full").vertices[0].double().numpy()
    assert np.allclose(out.vertices[0].double().numpy(), world @ R.T + cam.t, atol=1e-4)


def test_the_data_demo_notebook_places_the_smpl_block_in_the_colmap_world(smplx, model_files, smpl):
    """sitcoms3D's notebooks/data_demo.ipynb get_human_obj_mesh on our block, in a world of 0.4 m units: smplx.SMPL
    without transl, + camera_translation, through the COLMAP camtoworld with its translation x colmap_rescale,
    / colmap_rescale (human_to_nerf_space) = our body mesh in the world."""
    from services.humans.cameras import Camera
    from services.humans.exports import body_fit_entry, mesh_vertices
    from shared.contracts.humans import BodyParameters, PersonFit

    p = random_params(smpl, 1, 7)
    fit = PersonFit.model_construct(track_id=0, method="multishot", calibrated=True, params=BodyParameters(
        orient=p.orient[0].tolist(), transl=p.transl[0].tolist(), pose=p.pose[0].tolist(), shape=p.shape[0].tolist()))
    R = rotvec_to_rotmat(torch.tensor([[0.5, 0.1, -0.7]]))[0].double().numpy()
    cam = Camera(np.eye(3), R, np.array([0.3, -0.2, 6.0]), 640, 480)
    _, block = body_fit_entry(fit, cam, smpl, world_metres_per_unit=0.4)
    block = json.loads(json.dumps(block))
    layer = smplx.SMPL(str(model_files["npz"]), data_struct=smplx.utils.Struct(**model_files["arrays"]), num_betas=10)
    output = layer(betas=torch.tensor(block["betas"])[None], global_orient=torch.tensor(block["global_orient"])[None],
                   body_pose=torch.tensor(block["body_pose"])[None], return_verts=True)
    vertices = output.vertices + torch.tensor(block["camera_translation"])[None]
    colmap_rescale = float(block["colmap_rescale"])
    c2w = np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ cam.t
    pose_colmap = torch.from_numpy(c2w).float()
    pose_colmap[:3, 3] *= colmap_rescale
    vertices = torch.cat([vertices, torch.ones_like(vertices[..., 0:1])], dim=-1) @ pose_colmap.T
    colmap_world = vertices[0, :, :3].detach().double().numpy() / colmap_rescale
    assert colmap_rescale == 0.4
    np.testing.assert_allclose(colmap_world, mesh_vertices(smpl, [fit], 0.4)[0], atol=1e-3)


def test_translation_moves_joints_exactly_and_orientation_rotates_them(smpl):
    p = random_params(smpl, 2, 3)
    p.transl.zero_()
    p.orient.zero_()
    base = smpl(p, "full")
    moved = p.detach()
    moved.transl = torch.tensor([[0.5, -1.25, 2.0], [3.0, 0.25, -0.75]])
    out = smpl(moved, "full")
    assert torch.allclose(out.joints - base.joints, moved.transl[:, None].expand_as(base.joints), atol=1e-6)
    assert torch.allclose(out.vertices - base.vertices, moved.transl[:, None].expand_as(base.vertices), atol=1e-6)
    turned = p.detach()
    turned.orient = torch.tensor([[0.3, -0.2, 1.1], [0.0, 0.0, np.pi / 2]])
    rot = rotvec_to_rotmat(turned.orient)
    out = smpl(turned, "full")
    assert torch.allclose(out.joints, base.joints @ rot.transpose(1, 2), atol=1e-5)
    assert torch.allclose(out.vertices, base.vertices @ rot.transpose(1, 2), atol=1e-5)
    # A quarter turn about Z sends the body's left (+X) to +Y.
    assert not torch.allclose(out.joints[1], base.joints[1], atol=1e-2)
    left = out.joints[1, skeleton.JOINT_INDEX["left_hip"]] - out.joints[1, skeleton.JOINT_INDEX["right_hip"]]
    assert left[1] > 0.95 * left.norm() and abs(float(left[0])) < 0.1 * float(left.norm())


def test_canonical_frame_matches_anny(smpl):
    """Z up, facing -Y, the person's left +X; pelvis at the origin."""
    frame = canonical_frame(smpl.canonical_joints(smpl.default_shape(1))[0])
    left, up, forward = frame.T
    assert torch.allclose(left, torch.tensor([1.0, 0, 0]), atol=0.05)
    assert torch.allclose(up, torch.tensor([0.0, 0, 1]), atol=0.05)
    assert torch.allclose(forward, torch.tensor([0.0, -1, 0]), atol=0.05)
    j = smpl.canonical_joints(smpl.default_shape(1))[0]
    idx = skeleton.JOINT_INDEX
    assert j[idx["nose"], 2] > j[idx["left_shoulder"], 2] > j[idx["left_hip"], 2] > j[idx["left_ankle"], 2]
    assert j[idx["left_wrist"], 0] > 0.5 > -0.5 > j[idx["right_wrist"], 0]


def test_hinges_bend_knees_back_and_elbows_forward(smpl):
    idx = skeleton.JOINT_INDEX
    rest = smpl.canonical_joints(smpl.default_shape(1))[0]
    for h in smpl.hinges:
        p = smpl.zero_params(1)
        p.pose[0, h.pose_index] = torch.tensor(h.axis) * 1.0
        j = smpl(p).joints[0]
        end = {"left_knee": "left_ankle", "right_knee": "right_ankle",
               "left_elbow": "left_wrist", "right_elbow": "right_wrist"}[h.name]
        dy = float(j[idx[end], 1] - rest[idx[end], 1])
        assert (dy > 0.1) if "knee" in h.name else (dy < -0.1), (h.name, dy)  # body faces -Y


def test_gradients_flow_to_every_parameter(smpl):
    p = random_params(smpl, 2, 4)
    for t in (p.pose, p.orient, p.transl, p.shape):
        t.requires_grad_(True)
    out = smpl(p, "subset")
    (out.joints.square().sum() + out.vertices.square().sum() + out.height.sum()).backward()
    for name, t in (("pose", p.pose), ("orient", p.orient), ("transl", p.transl), ("shape", p.shape)):
        assert t.grad is not None and torch.isfinite(t.grad).all() and t.grad.abs().sum() > 0, name
    # Unposed bones (toes, wrists, hands) carry no parameter; each posed one moves some joint.
    assert (p.pose.grad.abs().sum((0, 2)) > 0).all()


def test_height_and_shape_bounds(smpl, model_files):
    arrays = model_files["arrays"]
    y = arrays["v_template"][:, 1]
    h0 = float(smpl.shape_state(smpl.default_shape(1)).height[0])
    assert h0 == pytest.approx(y.max() - y.min(), abs=1e-5)
    target = np.array([h0 - 0.03, h0, h0 + 0.04])
    shape = smpl.shape_for_height(target)
    assert np.allclose(smpl.shape_state(shape).height.numpy(), target, atol=1e-3)
    assert priors.shape_bounds(torch.tensor([[0.0] * 9 + [3.5], [-4.0] + [0.0] * 9]), smpl.shape_range).tolist() == pytest.approx([0.25, 1.0])


def test_the_shape_prior_pulls_betas_to_zero_not_to_anny_s_average(smpl):
    """The prior's centre is the model's own average body: betas 0 for SMPL (anny's sliders centre at 0.5)."""
    betas = torch.tensor([[0.0] * 10, [0.5] * 10])
    energy = priors.shape_l2(betas, smpl.default_shape(2), None)
    assert energy.tolist() == pytest.approx([0.0, 2.5])
    assert smpl.shape_range == (-3.0, 3.0)
    # The fitter itself: with nothing observed and no height prior, a free shape settles at the prior's centre.
    layout = Layout(root_of=(0,), pose_of=(0,), shape_of=(0,), obs_body=(0,))
    prob = Problem.build(
        layout, [[look_at_camera([0.0, -4.0, 1.5], [0.0, 0.0, 1.0])]], np.zeros((1, 1, skeleton.NUM_JOINTS, 2)),
        np.zeros((1, 1, skeleton.NUM_JOINTS)), np.full((1, 1), 100.0), np.eye(3)[None, None], np.array([[[0.0, 0.0, 1.0]]]),
        torch.full((1, 1, 10), 0.8), smpl.num_pose, dtype=smpl.dtype,
    )
    cfg = FitConfig(solver="adam", stages=(FitStage(iters=200, free=("shape",), lr=0.05),),
                            weights=FitWeights(height=0.0))
    assert fit(smpl, prob, cfg).params.shape.abs().max() < 0.01


def test_the_monocular_fitter_accepts_it(smpl):
    """fit_monocular end to end (Adam: SmplBody has no analytic Jacobian) lowers the reprojection error."""
    truth = smpl.zero_params(2)
    truth.pose[:, smpl.pose_names.index("left_knee"), 0] = 0.4
    truth.pose[:, smpl.pose_names.index("right_elbow"), 1] = 0.6
    truth.orient = torch.tensor([[0.0, 0.0, 0.3], [0.0, 0.0, -0.4]])
    truth.transl = torch.tensor([[-0.4, 0.0, 0.95], [0.4, 0.2, 0.95]])
    truth.shape = torch.tensor([[0.5] + [0.0] * 9, [-0.5] + [0.0] * 9])
    cam = look_at_camera([0.0, -4.0, 1.5], [0.0, 0.0, 1.0])
    joints = smpl(truth).joints.double().numpy()
    people = [person_from_joints(cam, j) for j in joints]
    fit = FitConfig(solver="adam", stages=(FitStage(iters=30, free=("root",), lr=0.05),
                                                   FitStage(iters=60, lr=0.02)))
    cfg = MonocularConfig(fit=fit, n_yaw=4, hypothesis_iters=10)
    start = fit_monocular(smpl, [cam, cam], people, shapes=truth.shape,
                          config=cfg.model_copy(update={"fit": fit.model_copy(update={"stages": (FitStage(iters=1, free=("root",), lr=1e-6),)})}))
    res = fit_monocular(smpl, [cam, cam], people, shapes=truth.shape, config=cfg)
    assert res.params.pose.shape == (2, 17, 3) and np.isfinite(res.joints).all()
    assert (res.reproj_px < 0.5 * start.reproj_px).all() and (res.reproj_px < 10.0).all(), (start.reproj_px, res.reproj_px)
    assert np.allclose(res.height_m, smpl.shape_state(truth.shape).height.numpy(), atol=1e-5)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("posedirs"), "needs the arrays"),
    (lambda a: a.update(v_template=a["v_template"][:100]), "v_template has shape"),
    (lambda a: a.update(J_regressor=a["J_regressor"][:23]), "J_regressor has shape"),
    (lambda a: a.update(f=a["f"].astype(np.int64) + V), "faces must be vertex indices"),
])
def test_malformed_model_files_are_input_errors(tmp_path, change, message):
    arrays = smpl_layout_arrays()
    change(arrays)
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InputError, match=message):
        load_smpl_arrays(tmp_path / "bad.npz")


def test_pickles_may_only_build_arrays(smplx, tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("this must not run",))

    (tmp_path / "evil.pkl").write_bytes(pickle.dumps({"v_template": Evil()}))
    with pytest.raises(InputError, match="refusing to unpickle builtins.print"):
        load_smpl_arrays(tmp_path / "evil.pkl")
    chumpy_like = b"\x80\x02cchumpy.ch\nCh\nq\x00."
    (tmp_path / "ch.pkl").write_bytes(chumpy_like)
    with pytest.raises(InputError, match="chumpy"):
        load_smpl_arrays(tmp_path / "ch.pkl")
    with pytest.raises(InputError, match="SMPL_FEMALE"):
        SmplBody(tmp_path, SmplConfig(gender="female"))


def test_the_stage_config_selects_smpl_and_rejects_a_missing_path(tmp_path, monkeypatch):
    """Runs without smplx: the model path is checked first."""
    monkeypatch.delenv("SITCOMS3D_SMPL_MODEL_PATH", raising=False)
    with pytest.raises(InputError, match="needs smpl_model_path"):
        build_body_model(HumansStageConfig(body_model="smpl"))
    with pytest.raises(InputError, match="not found"):
        build_body_model(HumansStageConfig(body_model="smpl", smpl_model_path=tmp_path / "SMPL_NEUTRAL.pkl"))
    with pytest.raises(InputError, match="no SMPL_MALE"):
        build_body_model(HumansStageConfig(body_model="smpl", smpl_model_path=tmp_path, smpl_gender="male"))
    (tmp_path / "notes.txt").write_text("not a model")
    with pytest.raises(InputError, match="expected .npz or .pkl"):
        build_body_model(HumansStageConfig(body_model="smpl", smpl_model_path=tmp_path / "notes.txt"))
    monkeypatch.setenv("SITCOMS3D_SMPL_MODEL_PATH", str(tmp_path))  # how a server supplies it: read when unset
    with pytest.raises(InputError, match="no SMPL_MALE"):
        build_body_model(HumansStageConfig(body_model="smpl", smpl_gender="male"))


def test_a_server_supplies_the_smpl_model_through_the_environment(model_files, monkeypatch):
    monkeypatch.setenv("SITCOMS3D_SMPL_MODEL_PATH", str(model_files["root"]))
    model = build_body_model(HumansStageConfig(body_model="smpl"))
    assert isinstance(model, SmplBody) and model.config.gender == "neutral"
    monkeypatch.setenv("SITCOMS3D_SMPL_MODEL_PATH", str(model_files["root"] / "missing.npz"))
    model = build_body_model(HumansStageConfig(body_model="smpl", smpl_model_path=model_files["npz"]))
    assert isinstance(model, SmplBody), "a path in the options (the CLI) wins over the environment"


def test_the_stage_config_builds_smpl(model_files):
    model = build_body_model(HumansStageConfig(body_model="smpl", smpl_model_path=model_files["npz"]))
    assert isinstance(model, SmplBody) and model.config.gender == "neutral"
