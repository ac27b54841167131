"""The people's exports read the way their consumers read them.

- human_data.json as the sitcoms3D release's data_demo notebook reads it (github.com/ethanweber/sitcoms3D,
  notebooks/data_demo.ipynb `get_human_obj_mesh` and sitcoms3D/utils/dataloader.py `human_to_nerf_space`): the
  block's keys, `torch.tensor(...)` of each (float32), `float(colmap_rescale)`, the body posed in the camera,
  moved by the COLMAP camtoworld whose translation is multiplied by colmap_rescale, then divided by it.
- Body GLBs and the scene GLB in trimesh 5.2.5 (a glTF 2.0 consumer, +Y up like every viewer): up-axis and
  metric size, in a world whose unit is not a metre (humans.json `world_scale`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.humans import exports, skeleton
from services.humans.body.so3 import rotmat_to_rotvec, rotvec_to_rotmat
from services.humans.cameras import Camera
from services.nerf.export import write_ply
from shared.contracts import artifacts as keys
from shared.contracts.boxes import Box
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.humans import BodyParameters, FrameHumans, HumansFile, PersonFit, WorldScale
from shared.contracts.keypoints import KeypointFrame, PersonKeypoints
from shared.errors import InputError
from shared.geometry.conventions import look_at
from shared.store.local import LocalStore

METRES_PER_UNIT = 0.4  # one world unit is 0.4 m: lengths in the world are 2.5x the metric ones
TILT = np.linalg.qr(np.array([[1.0, 0.3, 0.1], [-0.2, 1.0, 0.4], [0.1, -0.3, 1.0]]))[0]
TILT *= np.sign(np.linalg.det(TILT))  # the world's up is TILT @ z: no axis of the file's
UP = TILT @ np.array([0.0, 0.0, 1.0])


def world(metric_points) -> np.ndarray:
    """Metric, z-up points -> the tilted SfM world in its own unit."""
    return np.asarray(metric_points, float) @ TILT.T / METRES_PER_UNIT


def scene_cameras() -> CamerasFile:
    frames = []
    for i, az in enumerate(np.linspace(0, 2 * np.pi, 6, endpoint=False)):
        eye = world([3 * np.cos(az), 3 * np.sin(az), 1.5])
        frames.append(CameraFrame(image_name=f"images/f{i}.png", width=64, height=48, registered=True,
                                  intrinsics=[[50, 0, 32], [0, 50, 24], [0, 0, 1]],
                                  camtoworld=look_at(eye, world([0.0, 0.0, 1.0]), up=UP).tolist()))
    frames.append(CameraFrame(image_name="images/lost.png", width=64, height=48))
    return CamerasFile(frames=frames)


def standing_fit(body, camera: CameraFrame, track_id: int, detection: int = 0, at_metric_xy=(0.3, -0.2),
                 bend: float = 0.0) -> PersonFit:
    """An anny body standing upright on the floor z = 0 (metric) of the tilted world, expressed as the stage
    writes it: world-unit translation and joints."""
    params = body.zero_params(1)
    params.shape = body.default_shape(1)
    params.pose = params.pose + bend
    with torch.no_grad():
        rest = body(params, "full")
    lowest = float(rest.vertices[0, :, 2].min())  # canonical frame: z up, root at the origin
    metric_transl = np.array([*at_metric_xy, -lowest])
    transl_world = world(metric_transl)
    orient = rotmat_to_rotvec(torch.as_tensor(TILT)[None]).double()[0]
    metric = body.zero_params(1)
    metric.shape, metric.pose = params.shape, params.pose
    metric.orient = orient[None].to(body.dtype)
    metric.transl = torch.as_tensor(transl_world * METRES_PER_UNIT, dtype=body.dtype)[None]
    with torch.no_grad():
        out = body(metric)
    joints_world = out.joints[0].double().numpy() / METRES_PER_UNIT
    w2c = camera.w2c()
    joints_cam = joints_world @ w2c[:3, :3].T + w2c[:3, 3]
    uv = joints_cam[:, :2] / joints_cam[:, 2:] * 50 + np.array([32, 24])
    return PersonFit(
        track_id=track_id, detection=detection, box=Box(x0=float(uv[:, 0].min()), y0=float(uv[:, 1].min()),
                                                x1=float(uv[:, 0].max()), y1=float(uv[:, 1].max())),
        keypoints=np.c_[uv, np.ones(len(uv))].tolist(),
        params=BodyParameters(orient=orient.tolist(), transl=transl_world.tolist(),
                              pose=params.pose[0].double().tolist(), shape=params.shape[0].double().tolist()),
        joints_world=joints_world.tolist(), joints_camera=joints_cam.tolist(), height_m=float(rest.height[0]),
        reprojection_error_px=0.0, cost=0.0, method="multishot", shape_from="shot_change")


def humans_doc(body, cameras: CamerasFile, scale: WorldScale | None) -> HumansFile:
    f0 = cameras.frames[0]
    frames = [FrameHumans(image_name=f.image_name, calibrated=f.registered) for f in cameras.frames]
    frames[0].people = [standing_fit(body, f0, 0), standing_fit(body, f0, 1, 1, at_metric_xy=(-0.6, 0.4), bend=0.1)]
    frames[2].people = [standing_fit(body, cameras.frames[2], 0)]
    return HumansFile(body_model=type(body).__name__, joint_names=list(skeleton.JOINT_NAMES),
                      pose_bones=list(body.pose_names), shape_names=list(body.shape_names), structure_term=False,
                      world_scale=scale, frames=frames)


MEASURED = WorldScale(metres_per_unit=METRES_PER_UNIT, source="shot_changes", samples=4, spread=0.02)


def notebook_world_points(block: dict, body_points_in_camera: np.ndarray, c2w_colmap: np.ndarray) -> np.ndarray:
    """data_demo.ipynb get_human_obj_mesh + human_to_nerf_space (point_cloud_transform = I, scale_factor = 1):
    the posed body's points plus camera_translation, through the camtoworld with its translation times
    colmap_rescale, divided by colmap_rescale: COLMAP world points."""
    camera_translation = torch.tensor(block["camera_translation"])[None]
    colmap_rescale = float(block["colmap_rescale"])
    assert camera_translation.dtype == torch.float32
    vertices = torch.as_tensor(body_points_in_camera, dtype=torch.float32)[None] + camera_translation
    pose_colmap = torch.from_numpy(c2w_colmap).float()
    pose_colmap[:3, 3] *= colmap_rescale
    vertices = torch.cat([vertices, torch.ones_like(vertices[..., 0:1])], dim=-1) @ pose_colmap.T
    return vertices[0, :, :3].double().numpy() / colmap_rescale


def test_human_data_reads_like_the_release_notebook_with_a_non_metric_world(body):
    cams = scene_cameras()
    doc = humans_doc(body, cams, MEASURED)
    kp = {f.image_name: KeypointFrame(image=f.image_name, people=[PersonKeypoints(
        joints=np.asarray(p.keypoints)[:, :2].tolist(), confidence=[1.0] * skeleton.NUM_JOINTS, box=p.box, score=1.0)
        for p in f.people]) for f in doc.frames}
    cam_by_name = {f.image_name: Camera.from_frame(f) for f in cams.registered()}
    data = json.loads(json.dumps(exports.human_data(doc.frames, kp, cam_by_name, body,
                                                    exports.metres_per_unit(doc.world_scale))))
    # Named as the release's cameras.json names its frames (inside its images/ folder).
    assert set(data) == {f.image_name.removeprefix("images/") for f in cams.frames}
    rows = data["f0.png"]
    assert len(rows) == 2 and all(len(r["openpose_keypoints"]) == 75 for r in rows)
    for row, fit in zip(rows, doc.frames[0].people):
        block = row["anny"]
        assert {"global_orient", "camera_translation", "body_pose", "phenotype", "colmap_rescale"} <= set(block)
        assert isinstance(block["colmap_rescale"], float) and block["colmap_rescale"] == pytest.approx(METRES_PER_UNIT)
        # anny's block: the root's rotation and translation in the metric camera frame, so the body's canonical
        # joints go through the notebook's chain to our world joints.
        params = exports.params_of([fit], body.dtype)
        params.orient.zero_()
        params.transl.zero_()
        with torch.no_grad():
            canonical = body(params).joints[0].double().numpy()
        rot = rotvec_to_rotmat(torch.tensor(block["global_orient"], dtype=torch.float64)[None])[0].numpy()
        back = notebook_world_points(block, canonical @ rot.T, cams.frames[0].c2w())
        np.testing.assert_allclose(back, np.asarray(fit.joints_world), atol=1e-4 / METRES_PER_UNIT)
        # The camera translation is metric: the camera is 3 m from the people, not 3 / 0.4 m.
        assert 1.5 < np.linalg.norm(block["camera_translation"]) < 4.5


class SmplShapedRelease:
    """A body model whose release block has SMPL's shapes (smplx.SMPL: global_orient 3, body_pose 69, betas 10,
    camera_translation 3): the writer's part of the `smpl` block, without the licence-gated model file (the real
    SmplBody's block against smplx is tested in test_smpl_model.py, which skips without smplx)."""

    dtype = torch.float64

    def release_parameters(self, params, R, t):
        transl = params.transl @ R.T.to(params.transl.dtype) + t.to(params.transl.dtype)
        b = params.batch_size
        return "smpl", {"global_orient": params.orient, "camera_translation": transl,
                        "body_pose": torch.zeros(b, 69, dtype=self.dtype), "betas": params.shape[:, :10]}


def test_the_smpl_block_has_the_keys_shapes_and_colmap_rescale_the_notebook_reads():
    cam = Camera(np.eye(3), np.eye(3), np.array([0.0, 0.0, 2.0]), 64, 48)
    fit = PersonFit.model_construct(track_id=3, method="multishot", calibrated=True, params=BodyParameters(
        orient=[0.1, 0.2, 0.3], transl=[1.0, 2.0, 3.0], pose=[[0.0, 0.0, 0.0]], shape=[0.5] * 10))
    block, entry = exports.body_fit_entry(fit, cam, SmplShapedRelease(), world_metres_per_unit=0.25)
    entry = json.loads(json.dumps(entry))
    assert block == "smpl"
    assert {"camera_translation", "betas", "global_orient", "body_pose", "colmap_rescale"} <= set(entry)
    shapes = {k: tuple(torch.tensor(entry[k])[None].shape) for k in ("camera_translation", "betas", "global_orient",
                                                                     "body_pose")}
    assert shapes == {"camera_translation": (1, 3), "betas": (1, 10), "global_orient": (1, 3), "body_pose": (1, 69)}
    assert all(torch.tensor(entry[k]).dtype == torch.float32 for k in shapes)  # what the notebook's tensors are
    assert float(entry["colmap_rescale"]) == 0.25
    # Metric camera frame: world translation (1, 2, 3) units = (0.25, 0.5, 0.75) m, camera 2 units = 0.5 m back.
    np.testing.assert_allclose(entry["camera_translation"], [0.25, 0.5, 1.25], atol=1e-6)
    uncalibrated = fit.model_copy(update={"calibrated": False})
    assert exports.body_fit_entry(uncalibrated, cam, SmplShapedRelease(), 0.25)[1]["colmap_rescale"] == 1.0


def gltf_json(data: bytes) -> dict:
    return json.loads(data[20:20 + int.from_bytes(data[12:16], "little")])


def test_body_glb_is_y_up_and_metric_and_the_colmap_one_keeps_the_world(body, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    cams = scene_cameras()
    doc = humans_doc(body, cams, MEASURED)
    fit = doc.frames[0].people[0]
    verts = exports.mesh_vertices(body, [fit], METRES_PER_UNIT)[0]
    files = exports.body_files("p", verts, body.faces, fit, exports.viewer_frame(cams, doc.world_scale), "glb")
    assert set(files) == {"p.glb", "p_colmap.glb"}
    (tmp_path / "p.glb").write_bytes(files["p.glb"])
    (tmp_path / "p_colmap.glb").write_bytes(files["p_colmap.glb"])
    viewer = np.asarray(trimesh.load(tmp_path / "p.glb", force="mesh").vertices)
    extent = np.ptp(viewer, axis=0)
    # Standing: its height along +Y, in metres (the anny default body), not in the world's 0.4 m units.
    assert extent[1] == pytest.approx(fit.height_m, abs=0.02) and 1.5 < extent[1] < 2.0
    assert extent[1] > 1.4 * max(extent[0], extent[2])  # arms out at the rest pose: still tallest along Y
    head_up = viewer[:, 1].argmax()
    assert np.linalg.norm(viewer[head_up, [0, 2]] - viewer[:, [0, 2]].mean(0)) < 0.3  # the top is the head, not a hand
    extras = gltf_json(files["p.glb"])["scenes"][0]["extras"]
    assert extras["unit"] == "m" and extras["scale_source"] == "shot_changes"
    back = np.array(extras["world_from_file"])
    np.testing.assert_allclose(viewer @ back[:3, :3].T + back[:3, 3], verts, atol=1e-4)
    colmap = np.asarray(trimesh.load(tmp_path / "p_colmap.glb", force="mesh").vertices)
    np.testing.assert_allclose(colmap, verts, atol=1e-5)
    assert gltf_json(files["p_colmap.glb"])["scenes"][0]["extras"]["unit"] == "sfm"
    # No measured scale: the same file in SfM units, and saying so.
    unscaled = exports.body_files("p", verts, body.faces, fit, exports.viewer_frame(cams, None), "glb")["p.glb"]
    assert gltf_json(unscaled)["scenes"][0]["extras"]["unit"] == "sfm"


def write_run(body, tmp_path: Path, with_set: bool = True) -> tuple[Path, HumansFile]:
    out = tmp_path / "run"
    cams = scene_cameras()
    doc = humans_doc(body, cams, MEASURED)
    (out / "humans").mkdir(parents=True)
    (out / keys.CAMERAS).write_text(cams.to_json())
    (out / keys.HUMANS).write_text(doc.model_dump_json(by_alias=True))
    if with_set:  # the floor, 8 m square, as nerf/mesh.ply
        floor = world([[-4, -4, 0], [4, -4, 0], [4, 4, 0], [-4, 4, 0.0]]).astype(np.float32)
        write_ply(out / keys.NERF_MESH, floor, np.array([[0, 1, 2], [0, 2, 3]], np.int32))
    return out, doc


def test_scene_glb_holds_the_set_the_cameras_and_the_frames_people_upright_in_metres(body, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    from services.cli.main import main

    out, doc = write_run(body, tmp_path)
    target = tmp_path / "scene.glb"
    assert main(["scene-glb", str(out), "--out", str(target)]) == 0  # default frame: f0, two people
    loaded = trimesh.load(target)
    names = set(loaded.geometry)
    assert {"set", "person 0", "person 1"} <= names
    assert sum(n.startswith("frustum ") for n in names) == 6
    meta = gltf_json(target.read_bytes())
    assert len(meta["cameras"]) == 6 and meta["nodes"][[n.get("camera") for n in meta["nodes"]].index(0)]["name"] == "images/f0.png"
    extras = meta["scenes"][0]["extras"]
    assert extras["frame_name"] == "images/f0.png" and extras["unit"] == "m" and extras["set"] == keys.NERF_MESH
    dump = {g.metadata.get("name", k): g for k, g in zip(loaded.graph.nodes_geometry, loaded.dump())}
    floor_y = dump["set"].vertices[:, 1]
    edge = dump["set"].vertices[1] - dump["set"].vertices[0]
    assert np.ptp(floor_y) < 1e-4 and np.linalg.norm(edge) == pytest.approx(8.0, abs=1e-3)  # horizontal, 8 m
    for name in ("person 0", "person 1"):
        v = dump[name].vertices
        assert 1.5 < np.ptp(v[:, 1]) < 2.0, name  # upright along +Y, metres
        assert v[:, 1].min() == pytest.approx(floor_y[0], abs=0.01), name  # standing on the floor
    # The cameras 1.5 m above the floor, looking down -Z of their node at the people (glTF's camera axes).
    node = meta["nodes"][[n.get("camera") for n in meta["nodes"]].index(0)]
    assert node["translation"][1] - floor_y[0] == pytest.approx(1.5, abs=1e-4)
    q = np.array(node["rotation"])
    x, y, z, w = q
    forward = -np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    to_people = dump["person 0"].vertices.mean(0) - np.array(node["translation"])
    assert forward @ to_people / np.linalg.norm(to_people) > 0.9


def test_scene_glb_refuses_unknown_and_unregistered_frames_and_says_what_is_missing(body, tmp_path, capsys):
    from services.cli.main import main

    out, doc = write_run(body, tmp_path, with_set=False)
    assert main(["scene-glb", str(out), "--frame", "images/nope.png", "--out", str(tmp_path / "x.glb")]) == 2
    assert "images/nope.png" in capsys.readouterr().err
    assert main(["scene-glb", str(out), "--frame", "images/lost.png", "--out", str(tmp_path / "x.glb")]) == 2
    assert "no registered camera" in capsys.readouterr().err
    assert not (tmp_path / "x.glb").exists()
    assert main(["scene-glb", str(tmp_path / "empty"), "--out", str(tmp_path / "x.glb")]) == 2
    assert "cameras.json" in capsys.readouterr().err
    # Without a set mesh the scene still holds the cameras and people, and says there was no set.
    data = exports.scene_glb(scene_cameras(), doc, "images/f2.png", body, None, "none: no nerf stage")
    assert gltf_json(data)["scenes"][0]["extras"]["set"] == "none: no nerf stage"
    with pytest.raises(InputError, match="no frame with a registered camera has a fitted person"):
        exports.default_scene_frame(doc.model_copy(update={"frames": [FrameHumans(image_name="a")]}))


KHRONOS_VALIDATE = """const fs = require('fs'); const validator = require('gltf-validator');
validator.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1]))).then((r) => console.log(JSON.stringify(
  {errors: r.issues.numErrors, warnings: r.issues.numWarnings, messages: r.issues.messages.slice(0, 8)})));"""


def khronos_report(path: Path) -> dict:
    """The Khronos glTF validator (npm `gltf-validator`, found through NODE_PATH) on a file."""
    import shutil
    import subprocess

    node = shutil.which("node")
    if node is None or subprocess.run([node, "-e", "require.resolve('gltf-validator')"], capture_output=True).returncode:
        pytest.skip("the Khronos glTF validator is not installed (npm install gltf-validator; NODE_PATH=.../node_modules)")
    done = subprocess.run([node, "-e", KHRONOS_VALIDATE, str(path)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_the_khronos_validator_finds_no_error_in_the_scene_and_body_glbs(body, tmp_path):
    out, doc = write_run(body, tmp_path)
    cams = scene_cameras()
    scene = tmp_path / "scene.glb"
    set_mesh, source = exports.set_mesh_from_store(LocalStore(out), tmp_path)
    scene.write_bytes(exports.scene_glb(cams, doc, "images/f0.png", body, set_mesh, source))
    fit = doc.frames[0].people[0]
    verts = exports.mesh_vertices(body, [fit], METRES_PER_UNIT)[0]
    files = exports.body_files("p", verts, body.faces, fit, exports.viewer_frame(cams, doc.world_scale), "glb")
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    for path in (scene, tmp_path / "p.glb", tmp_path / "p_colmap.glb"):
        report = khronos_report(path)
        assert report["errors"] == 0 and report["warnings"] == 0, (path.name, report["messages"])
