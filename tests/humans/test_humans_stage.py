"""The humans stage end to end on a synthetic two-shot scene given as OpenPose files, its API routes,
and the embedded runner accepting `--stages humans` on an OUT that already has cameras."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import redis
import torch
from fastapi.testclient import TestClient

from evaluation.humans import metrics
from services.humans import skeleton
from services.humans.config import HumansStageConfig
from services.humans.stage import SPEC, main
from services.sfm.export import release_image_name
from shared.geometry.density_grid import DensityGrid
from shared.config import Settings
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame, CamerasFile
from shared.contracts.humans import HumansFile, PeopleFile, ReidFile
from shared.stage_context import SilentContext
from shared.stage_contract import StageRun
from shared.store.local import LocalStore
from evaluation.humans.synthetic import look_at_camera as look_at, random_bodies
from tests.humans.test_glb import read_glb
from tests.conftest import folder_roots, redis_db_url

API_REDIS = redis_db_url(13)
ACME = {"X-API-Key": "key-acme"}
GLOBEX = {"X-API-Key": "key-globex"}

# Shot s1 (camera A) then shot s2 (camera B); the bodies drift 1 cm per frame along x.
SHOTS = [("s1", "a", 0), ("s1", "a", 1), ("s1", "a", 2), ("s2", "b", 3), ("s2", "b", 4)]
CAMS = {"a": look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9]), "b": look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9])}


def stage_run(out: Path, ctx: SilentContext | None = None, episode: Path | None = None) -> StageRun:
    """A run over the store folder `out`, scratch space beside it."""
    work = out.parent / f"{out.name}_work"
    work.mkdir(exist_ok=True)
    return StageRun(store=LocalStore(out), ctx=ctx or SilentContext(), work_dir=work, episode_dir=episode)


def image_name(shot: str, t: int) -> str:
    return f"{shot}/frame_{t:03d}.jpg"


def camera_frame(name: str, shot: str, t: int, cam) -> CameraFrame:
    w2c = np.eye(4)
    w2c[:3, :3], w2c[:3, 3] = cam.R, cam.t
    return CameraFrame(image_name=name, width=cam.width, height=cam.height, intrinsics=cam.K.tolist(),
                       camtoworld=np.linalg.inv(w2c).tolist(), registered=True, shot=shot, time_s=float(t))


def openpose_person(cam, joints: np.ndarray) -> dict:
    xy = cam.project(joints)
    b_xy, b_c = skeleton.to_body25(xy, np.ones(len(xy)))
    return {"pose_keypoints_2d": np.concatenate([b_xy, b_c[:, None]], 1).reshape(-1).tolist()}


def build_scene(root: Path, body, metres_per_unit: float = 1.0, height_m: float | None = None) -> dict:
    """Episode folder with OpenPose files and an OUT store holding cameras.json; the truth (metres).
    `metres_per_unit`: cameras.json's world unit, as an SfM world has its own; `height_m`: both people's height."""
    truth = random_bodies(body, 2, seed=11, spread=0.6)
    if height_m is not None:
        truth.shape = body.shape_for_height(torch.full((2,), height_m))
    episode, out = root / "episode", root / "out"
    frames, truth_joints = [], {}
    for shot, cam_key, t in SHOTS:
        cam = CAMS[cam_key]
        name = image_name(shot, t)
        params = truth.detach()
        params.transl = params.transl + torch.tensor([0.01 * t, 0.0, 0.0])
        joints = body(params).joints.double().numpy()
        order = [0, 1] if shot == "s1" else [1, 0]  # detection k of the frame is person order[k]
        people = [openpose_person(cam, joints[p]) for p in order]
        if t == 1:  # a broken detection: every joint NaN or zero confidence
            people.append({"pose_keypoints_2d": [float("nan")] * 30 + [0.0] * 45})
        path = episode / "openpose" / f"{Path(name).with_suffix('')}_keypoints.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"version": 1.3, "people": people}).replace("NaN", "null"))
        frames.append(camera_frame(name, shot, t, cam.with_world(cam.R, cam.t / metres_per_unit)))
        truth_joints[name] = {k: joints[p] for k, p in enumerate(order)}
    out.mkdir(parents=True)
    (out / keys.CAMERAS).write_text(CamerasFile(frames=frames).to_json())
    return {"episode": episode, "out": out, "truth": truth_joints, "heights": body(truth).height.numpy()}


@pytest.fixture(scope="module")
def staged(body, tmp_path_factory):
    scene = build_scene(tmp_path_factory.mktemp("humans_stage"), body)
    ctx = SilentContext()
    conf = HumansStageConfig(keypoints="openpose", export_meshes=True)
    summary = main(conf, stage_run(scene["out"], ctx, scene["episode"]), body=body)
    return {**scene, "summary": summary, "ctx": ctx}


def _humans(out: Path) -> HumansFile:
    return HumansFile.model_validate_json((out / keys.HUMANS).read_text())


def test_identities_survive_the_shot_change(staged):
    doc = _humans(staged["out"])
    assert [f.image_name for f in doc.frames] == [image_name(s, t) for s, _, t in SHOTS]
    # Person p of the truth -> its track ids over all frames: one id each, two people.
    ids: dict[int, set[int]] = {0: set(), 1: set()}
    for f in doc.frames:
        order = [0, 1] if f.shot == "s1" else [1, 0]
        assert len(f.people) == 2
        for p in f.people:
            ids[order[p.detection]].add(p.track_id)
    assert all(len(v) == 1 for v in ids.values()) and ids[0] != ids[1]
    reid_doc = ReidFile.model_validate_json((staged["out"] / keys.HUMANS_REID).read_text())
    (change,) = reid_doc.shot_changes
    assert (change.frame_a, change.frame_b) == (image_name("s1", 2), image_name("s2", 3))
    assert sorted((m.detection_a, m.detection_b) for m in change.matches) == [(0, 1), (1, 0)]
    people = PeopleFile.model_validate_json((staged["out"] / keys.HUMANS_PEOPLE).read_text())
    assert len(people.people) == 2
    for person in people.people:
        truth_id = next(p for p, v in ids.items() if person.track_id in v)
        assert person.height_source == "shot_change" and person.frames == 5
        assert abs(person.height_m - staged["heights"][truth_id]) < 0.05


def test_world_joints_near_the_truth(staged):
    doc = _humans(staged["out"])
    for f in doc.frames:
        for p in f.people:
            err = float(metrics.mpjpe(np.asarray(p.joints_world), staged["truth"][f.image_name][p.detection]))
            limit = 0.03 if p.method == "multishot" else 0.12
            assert err < limit, (f.image_name, p.detection, p.method, err)
            assert p.reprojection_error_px < 8.0
    methods = {(f.image_name, p.method) for f in doc.frames for p in f.people}
    assert (image_name("s1", 2), "multishot") in methods and (image_name("s2", 3), "multishot") in methods
    assert (image_name("s1", 0), "monocular") in methods
    # Camera coordinates are the world joints seen from the frame's camera.
    f0 = doc.frames[0].people[0]
    assert np.allclose(CAMS["a"].to_camera(np.asarray(f0.joints_world)), f0.joints_camera, atol=1e-4)


def test_outputs_validate_and_warn(staged):
    out, ctx, summary = staged["out"], staged["ctx"], staged["summary"]
    doc = _humans(out)
    assert doc.structure_term is False and len(doc.joint_names) == 23
    assert any("density grid" in w and "structure term" in w for w in ctx.warnings)
    assert any(image_name("s1", 1) in w and "skipped" in w for w in ctx.warnings)
    assert doc.frame(image_name("s1", 1)).skipped
    assert summary.shot_changes == 1 and summary.matches == 2 and summary.people == 2
    assert summary.multishot_fits == 4 and summary.monocular_fits == 6 and summary.detections_skipped == 1
    data = json.loads((out / keys.EXPORT_HUMAN_DATA).read_text())
    a, b = release_image_name(image_name("s1", 2)), release_image_name(image_name("s2", 3))  # the release's flat names
    row = data[b][0]
    assert len(row["openpose_keypoints"]) == 75 and row["anny"]["method"] == "multishot"
    pairs = json.loads((out / keys.EXPORT_HUMAN_PAIRS).read_text())
    assert sorted(pairs) == sorted([[a, 0, b, 1], [a, 1, b, 0]])
    meshes = sorted((out / keys.HUMANS_MESHES_PREFIX).rglob("*.glb"))
    colmap = [m for m in meshes if m.name.endswith("_colmap.glb")]
    assert len(meshes) == 20 and len(colmap) == 10  # each body +Y up for viewers, and in the SfM world
    _, mesh = read_glb(meshes[0].read_bytes())
    assert mesh["POSITION"].shape == (13718, 3) and mesh["indices"].size % 3 == 0 and mesh["indices"].max() < 13718
    scene, _ = read_glb((out / keys.HUMANS_SCENE_GLB).read_bytes())  # cameras and the busiest frame's people
    assert scene["scenes"][0]["extras"]["frame_name"] in {f.image_name for f in doc.frames}
    assert keys.HUMANS_SCENE_GLB in summary.artifacts
    assert set(summary.artifacts) >= {keys.HUMANS, keys.HUMANS_REID, keys.HUMANS_PEOPLE, keys.HUMANS_KEYPOINTS}


def test_missing_openpose_folder_and_cameras_are_typed_errors(body, tmp_path, staged):
    from shared.errors import MissingArtifact

    empty = tmp_path / "out"
    empty.mkdir()
    with pytest.raises(MissingArtifact):
        main(HumansStageConfig(keypoints="openpose"), stage_run(empty, SilentContext(), staged["episode"]), body=body)
    with pytest.raises(MissingArtifact):
        main(HumansStageConfig(keypoints={"source": "openpose", "openpose_dir": "nowhere"}), stage_run(staged["out"], SilentContext(), staged["episode"]), body=body)
    with pytest.raises(ValueError, match="relative path inside the episode folder"):
        HumansStageConfig(keypoints={"source": "openpose", "openpose_dir": "../elsewhere"})


# ----------------------------------------------------------------------------- API
@pytest.fixture
def client(tmp_path):
    from services.api.main import create_app

    redis.Redis.from_url(API_REDIS).flushdb()
    (tmp_path / "episodes" / "ep").mkdir(parents=True)
    import cv2

    (tmp_path / "episodes" / "ep" / "a.jpg").write_bytes(cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))[1].tobytes())
    settings = Settings(redis_url=API_REDIS, store_root=tmp_path / "store",
                        tenant_sources=folder_roots(tmp_path / "episodes"),
                        api_keys="key-acme:acme,key-globex:globex")
    with TestClient(create_app(settings)) as c:
        yield c, settings, tmp_path / "episodes" / "ep"
    redis.Redis.from_url(API_REDIS).flushdb()


def test_api_routes_serve_the_stage_outputs(client, staged):
    c, settings, folder = client
    r = c.post("/v1/episodes", json={"source": {"kind": "folder", "path": str(folder)}, "stages": ["sfm", "humans"]},
               headers=ACME)
    assert r.status_code == 202, r.text
    ep = r.json()["episode_id"]
    frame = image_name("s2", 3)
    before = c.get(f"/v1/episodes/{ep}/people", headers=ACME)
    assert before.status_code == 409 and before.json()["error"]["code"] == "missing_artifact"
    assert "queued" in before.json()["error"]["message"]
    assert c.get(f"/v1/episodes/{ep}/frames/{frame}/humans", headers=ACME).status_code == 409
    # Put the stage's outputs where the episode's artifacts live.
    prefix = settings.store_root / "tenants" / "acme" / "episodes" / ep
    for key in (keys.HUMANS, keys.HUMANS_PEOPLE):
        (prefix / key).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(staged["out"] / key, prefix / key)
    people = c.get(f"/v1/episodes/{ep}/people", headers=ACME)
    assert people.status_code == 200, people.text
    assert PeopleFile.model_validate(people.json()).people[0].height_m > 1.0
    humans = c.get(f"/v1/episodes/{ep}/frames/{frame}/humans", headers=ACME)
    assert humans.status_code == 200, humans.text
    body = humans.json()
    assert body["image_name"] == frame and len(body["people"]) == 2 and body["people"][0]["method"] == "multishot"
    assert c.get(f"/v1/episodes/{ep}/frames/s9/none.jpg/humans", headers=ACME).status_code == 404
    assert c.get(f"/v1/episodes/{ep}/people", headers=GLOBEX).status_code == 404
    assert c.get(f"/v1/episodes/{ep}/frames/{frame}/humans", headers=GLOBEX).status_code == 404
    assert c.get(f"/v1/episodes/{ep}/people").status_code == 401


# ----------------------------------------------------------------------------- embedded runs
def store_with_a_floor(staged: dict, out: Path) -> Path:
    """A store holding the scene's cameras and a floor (z < 0) as the density grid: E_structure on, no warning."""
    out.mkdir()
    shutil.copy(staged["out"] / keys.CAMERAS, out / keys.CAMERAS)
    grid = DensityGrid.from_box(np.array([-2.0, -2.0, -0.3]), np.array([2.0, 2.0, 2.2]), 0.1)
    z = grid.voxel_centers_world()[:, 2].reshape(grid.sigma.shape)
    (out / "nerf").mkdir()
    DensityGrid.create(np.where(z < 0.0, 100.0, 0.0), grid.world_to_grid).save(out / "nerf" / "density_grid.npz")
    return out


def test_embedded_run_accepts_humans_after_cameras(body, staged, tmp_path):
    from services.pipeline.embedded import run_embedded
    from services.pipeline.registry import parse_stages

    assert [s.value for s in parse_stages(["humans", "sfm"])] == ["sfm", "humans"]
    out = store_with_a_floor(staged, tmp_path / "out")
    written = run_embedded(staged["episode"], out, ["humans"], options={"humans": {"keypoints": "openpose"}}, progress=False)
    assert keys.HUMANS in written["humans"]
    doc = _humans(out)
    assert doc.structure_term is True
    assert sum(len(f.people) for f in doc.frames) == 10


def test_direct_run_reads_the_grid_into_its_work_dir(body, staged, tmp_path):
    """The stage on the contract: main(conf, StageRun) with a density grid in the store turns E_structure on
    and keeps its scratch copy of the grid in run.work_dir."""
    out = store_with_a_floor(staged, tmp_path / "out")
    run = stage_run(out, SilentContext(), staged["episode"])
    conf = SPEC.make_config({"keypoints": "openpose"}, preset="quick")
    summary = SPEC.main(conf, run, body=body)
    assert summary.structure_term is True and _humans(out).structure_term is True
    assert (run.work_dir / "density_grid.npz").is_file()
    assert sum(len(f.people) for f in _humans(out).frames) == 10
    assert not any("density grid" in w for w in run.ctx.warnings)


# ----------------------------------------------------------------------------- real frames, detected keypoints
def test_detect_path_on_two_pose2sim_cameras(body, tmp_path):
    """Two synchronized pose2sim cameras as two shots: detected keypoints, one person, placed in the world."""
    import tomllib

    import cv2

    from tests.conftest import shared_data

    trial = shared_data("pose2sim_lab", "Pose2Sim", "S00_Demo_Session", "S00_P00_SingleParticipant",
                        "S00_P00_T01_BalancingTrial")
    calib = tomllib.loads((trial.parents[1] / "S00_Calibration" / "Calib_qualisys.toml").read_text())
    out = tmp_path / "out"
    frames = []
    instant = 40
    for shot, cam in (("c1", 1), ("c2", 2)):
        c = calib[f"cam_{cam:02d}"]
        cap = cv2.VideoCapture(str(trial / "videos" / f"cam{cam:02d}.mp4"))
        cap.set(cv2.CAP_PROP_POS_FRAMES, instant)
        ok, bgr = cap.read()
        assert ok
        name = f"cam{cam:02d}/{instant:04d}.jpg"
        (out / "frames" / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out / "frames" / name), bgr)
        R, _ = cv2.Rodrigues(np.array(c["rotation"], float))
        w2c = np.eye(4)
        w2c[:3, :3], w2c[:3, 3] = R, c["translation"]
        frames.append(CameraFrame(image_name=name, width=bgr.shape[1], height=bgr.shape[0], intrinsics=c["matrix"],
                                  camtoworld=np.linalg.inv(w2c).tolist(), registered=True, shot=shot,
                                  time_s=instant / 60 + (0.001 if cam == 2 else 0.0)))
    (out / keys.CAMERAS).write_text(CamerasFile(frames=frames).to_json())
    ctx = SilentContext()
    summary = main(HumansStageConfig(keypoints="detect"), stage_run(out, ctx, None), body=body)
    assert summary.keypoint_source == "detect" and summary.timings_s["keypoints_per_frame_s"] > 0
    doc = _humans(out)
    # cam01 also sees the experimenter at the back of the room: a second person, never matched.
    assert [len(f.people) for f in doc.frames] == [2, 1]
    (b,) = doc.frames[1].people
    (a,) = [p for p in doc.frames[0].people if p.track_id == b.track_id]
    (other,) = [p for p in doc.frames[0].people if p.track_id != b.track_id]
    assert a.method == b.method == "multishot" and other.method == "monocular"
    assert len(PeopleFile.model_validate_json((out / keys.HUMANS_PEOPLE).read_text()).people) == 2
    # Against Pose2Sim's 4-view triangulation of OpenPose (a different detector): within 10 cm.
    trc = (trial / "pose-3d" / "S00_P00_T01_BalancingTrial_0-100.trc").read_text().splitlines()
    names = [x for x in trc[3].split("\t")[2:] if x]
    row = np.array([float(v) for v in trc[5 + instant].split("\t")[2 : 2 + 3 * len(names)]]).reshape(-1, 3)[:, [2, 0, 1]]
    pairs = {"LKnee": "left_knee", "RKnee": "right_knee", "LAnkle": "left_ankle", "RAnkle": "right_ankle",
             "LShoulder": "left_shoulder", "RShoulder": "right_shoulder", "LHip": "left_hip", "RHip": "right_hip"}
    truth = np.stack([row[names.index(k)] for k in pairs])
    fitted = np.asarray(a.joints_world)[[skeleton.JOINT_INDEX[v] for v in pairs.values()]]
    assert float(metrics.mpjpe(fitted, truth)) < 0.10


# ----------------------------------------------------------------------------- precomputed sources, cancellation
def test_precomputed_keypoints_are_rescaled_and_matched_by_name(tmp_path):
    """Keypoints are in source-image pixels: a frame downscaled at ingest gets them scaled too; COCO
    images match frames by name or basename; frames without detections get none, with a warning."""
    import cv2

    from services.humans.keypoints.sources import SourceFrame, precomputed_keypoints

    episode = tmp_path / "ep"
    (episode / "shot1").mkdir(parents=True)
    cv2.imwrite(str(episode / "shot1" / "a.jpg"), np.zeros((100, 200, 3), np.uint8))  # 200 x 100 source
    kp = [0.0] * 51
    for j, (x, y) in enumerate([(100, 20), (110, 20), (90, 20)] + [(100 + j, 30 + 4 * j) for j in range(3, 17)]):
        kp[3 * j : 3 * j + 3] = [x, y, 2]
    coco = {"images": [{"id": 1, "file_name": "a.jpg"}], "annotations": [{"image_id": 1, "keypoints": kp, "bbox": [80, 10, 60, 80]}]}
    (episode / "keypoints.json").write_text(json.dumps(coco))
    frames = [SourceFrame(image_name="shot1/a.jpg", width=100, height=50, source="shot1/a.jpg"),
              SourceFrame(image_name="shot1/b.jpg", width=100, height=50, source="shot1/b.jpg")]
    warnings: list[str] = []
    found = precomputed_keypoints(HumansStageConfig(keypoints="coco").keypoints, episode, frames, warnings.append)
    (person,) = found["shot1/a.jpg"].people
    assert np.allclose(person.xy()[0], [50.0, 10.0]) and np.isclose(person.box.x0, 40.0)
    assert person.image == "shot1/a.jpg" and found["shot1/b.jpg"].people == []
    assert any("shot1/b.jpg" in w for w in warnings)


def test_precomputed_keypoints_linking_outside_the_episode_folder_are_not_read(tmp_path):
    """A symlink in the episode folder must not read another tenant's folder."""
    from services.humans.keypoints.sources import SourceFrame, precomputed_keypoints
    from shared.errors import InputError

    other = tmp_path / "other_tenant"
    (other / "openpose").mkdir(parents=True)
    person = {"pose_keypoints_2d": [10.0, 10.0, 0.9] * 25}
    (other / "openpose" / "a_keypoints.json").write_text(json.dumps({"people": [person]}))
    (other / "keypoints.json").write_text(json.dumps({"images": [], "annotations": []}))
    frames = [SourceFrame(image_name="a.jpg", width=100, height=50)]
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / "openpose").symlink_to(other / "openpose")
    (linked / "keypoints.json").symlink_to(other / "keypoints.json")
    for source in ("openpose", "coco"):
        with pytest.raises(InputError, match="links outside the episode folder"):
            precomputed_keypoints(HumansStageConfig(keypoints=source).keypoints, linked, frames, print)
    one_file = tmp_path / "one_file"
    (one_file / "openpose").mkdir(parents=True)
    (one_file / "openpose" / "a_keypoints.json").symlink_to(other / "openpose" / "a_keypoints.json")
    warnings: list[str] = []
    found = precomputed_keypoints(HumansStageConfig(keypoints="openpose").keypoints, one_file, frames, warnings.append)
    assert found["a.jpg"].people == [] and any("outside the episode folder" in w for w in warnings)
    (one_file / "openpose" / "a_keypoints.json").unlink()
    (one_file / "openpose" / "a_keypoints.json").write_text(json.dumps({"people": [person]}))
    found = precomputed_keypoints(HumansStageConfig(keypoints="openpose").keypoints, one_file, frames, print)
    assert len(found["a.jpg"].people) == 1, "the same file inside the folder is read"


def test_cancellation_stops_the_stage(body, staged, tmp_path):
    from shared.errors import Cancelled

    class CancelLater(SilentContext):
        def __init__(self, after: int) -> None:
            super().__init__()
            self.calls, self.after = 0, after

        def cancelled(self) -> bool:
            self.calls += 1
            return self.calls > self.after

    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(staged["out"] / keys.CAMERAS, out / keys.CAMERAS)
    for after in (0, 8):
        with pytest.raises(Cancelled):
            main(HumansStageConfig(keypoints="openpose"), stage_run(out, CancelLater(after), staged["episode"]), body=body)
        assert not (out / keys.HUMANS).exists()
