"""People in every frame, not only in those SfM registered: a frame without a registered camera still gets its
keypoints, its tracks and a monocular fit in its own camera frame with an estimated focal (its shot's registered
frames', else the default field of view), marked `calibrated: false`, and joins the identities of its shot only."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from evaluation.humans import metrics
from evaluation.humans.synthetic import look_at_camera as look_at, random_bodies
from services.humans import skeleton
from services.humans.config import HumansStageConfig
from services.humans.stage import main
from shared.contracts import artifacts as keys
from shared.contracts.cameras import CameraFrame, CamerasFile, LensDistortion
from shared.contracts.humans import HumansFile, ReidFile
from shared.stage_context import SilentContext
from tests.conftest import REPO_ROOT
from tests.humans.test_humans_stage import camera_frame, image_name, openpose_person, stage_run

# s1 (camera a) and s2 (camera b) as in test_humans_stage; s2's second frame lost its camera (SfM did not
# register it), and shot s3 (camera c) has no registered frame at all.
SHOTS = [("s1", "a", 0), ("s1", "a", 1), ("s2", "b", 2), ("s2", "b", 3), ("s3", "c", 4), ("s3", "c", 5)]
UNREGISTERED = {image_name("s2", 3), image_name("s3", 4), image_name("s3", 5)}
# Camera c's focal is the default field of view's (focal_factor 1.0 * the long side): the fit's guess is right.
CAMS = {"a": look_at([0.0, -5.0, 1.4], [0.0, 0.0, 0.9]), "b": look_at([4.0, -3.0, 1.6], [0.0, 0.0, 0.9]),
        "c": look_at([-3.5, -3.5, 1.5], [0.0, 0.0, 0.9], focal=1280.0)}


def unregistered(frame: CameraFrame) -> CameraFrame:
    return frame.model_copy(update={"registered": False, "camtoworld": None, "intrinsics": None})


@pytest.fixture(scope="module")
def staged(body, tmp_path_factory):
    root = tmp_path_factory.mktemp("uncalibrated")
    episode, out = root / "episode", root / "out"
    truth = random_bodies(body, 2, seed=11, spread=0.6)
    frames, truth_cam = [], {}
    for shot, cam_key, t in SHOTS:
        cam, name = CAMS[cam_key], image_name(shot, t)
        params = truth.detach()
        params.transl = params.transl + torch.tensor([0.01 * t, 0.0, 0.0])
        joints = body(params).joints.double().numpy()
        path = episode / "openpose" / f"{Path(name).with_suffix('')}_keypoints.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"people": [openpose_person(cam, joints[p]) for p in (0, 1)]}))
        f = camera_frame(name, shot, t, cam)
        frames.append(unregistered(f) if name in UNREGISTERED else f)
        truth_cam[name] = [cam.to_camera(joints[p]) for p in (0, 1)]
    out.mkdir(parents=True)
    (out / keys.CAMERAS).write_text(CamerasFile(frames=frames).to_json())
    ctx = SilentContext()
    summary = main(HumansStageConfig(keypoints="openpose"), stage_run(out, ctx, episode), body=body)
    doc = HumansFile.model_validate_json((out / keys.HUMANS).read_text())
    return {"out": out, "doc": doc, "summary": summary, "ctx": ctx, "truth_cam": truth_cam}


def test_unregistered_frames_hold_their_people_marked_uncalibrated(staged):
    doc, summary = staged["doc"], staged["summary"]
    assert [f.image_name for f in doc.frames] == [image_name(s, t) for s, _, t in SHOTS]
    assert summary.frames == 6 and summary.uncalibrated_frames == 3
    for f in doc.frames:
        assert len(f.people) == 2, f.image_name
        assert f.calibrated is (f.image_name not in UNREGISTERED)
        assert all(p.calibrated is f.calibrated for p in f.people)
    by_name = {f.image_name: f for f in doc.frames}
    # The focal: a registered frame's own; s2's lost frame takes its shot's; s3 the default field of view.
    assert by_name[image_name("s2", 3)].focal_source == "shot"
    assert by_name[image_name("s2", 3)].focal_px == pytest.approx(CAMS["b"].K[0, 0])
    assert {by_name[image_name("s3", t)].focal_source for t in (4, 5)} == {"default_fov"}
    assert by_name[image_name("s3", 4)].focal_px == pytest.approx(1.0 * max(CAMS["c"].width, CAMS["c"].height))
    assert by_name[image_name("s1", 0)].focal_source == "cameras" and by_name[image_name("s1", 0)].calibrated
    assert any("3 of 6 frames have no registered camera" in w for w in staged["ctx"].warnings)


def test_uncalibrated_fits_are_right_in_their_own_camera_frame(staged):
    for f in staged["doc"].frames:
        if f.calibrated:
            continue
        for p in f.people:
            cam_joints = np.asarray(p.joints_camera)
            assert np.allclose(cam_joints, p.joints_world)  # the frame's camera is its world
            truth = staged["truth_cam"][f.image_name][p.detection]
            # s2's lost frame has its shape from the shot change and starts from its calibrated neighbour's fit
            # (carried into its camera frame): as good as a calibrated monocular fit. s3 has only the default
            # focal and the height prior of a free shape: the pose holds, the depth within 20 %.
            pose_err = float(metrics.mpjpe(cam_joints - cam_joints.mean(0), truth - truth.mean(0)))
            depth_err = abs(cam_joints[:, 2].mean() - truth[:, 2].mean())
            if f.shot == "s2":
                assert pose_err < 0.08 and depth_err < 0.10, (f.image_name, p.detection, pose_err, depth_err)
            else:
                assert pose_err < 0.20 and depth_err < 0.2 * truth[:, 2].mean(), (f.image_name, p.detection)
            assert p.reprojection_error_px < 8.0


def test_identities_join_the_shot_and_never_cross_without_cameras(staged):
    doc = staged["doc"]
    ids = {(f.image_name, p.detection): p.track_id for f in doc.frames for p in f.people}
    # Each person keeps one id over s1 and s2 (matched at the calibrated change s1 -> s2), the lost frame included.
    for d in (0, 1):
        assert len({ids[(image_name(s, t), d)] for s, _, t in SHOTS[:4]}) == 1
    assert ids[(image_name("s1", 0), 0)] != ids[(image_name("s1", 0), 1)]
    s2_lost = {p.detection: p for p in doc.frame(image_name("s2", 3)).people}
    assert all(p.shape_from == "shot_change" for p in s2_lost.values())
    # s3 has no calibrated frame: its two people are tracked within the shot, linked to no one before.
    s3 = {ids[(image_name("s3", t), d)] for t in (4, 5) for d in (0, 1)}
    assert len(s3) == 2 and not s3 & {ids[(image_name("s1", 0), d)] for d in (0, 1)}
    for d in (0, 1):
        assert ids[(image_name("s3", 4), d)] == ids[(image_name("s3", 5), d)]
    reid = ReidFile.model_validate_json((staged["out"] / keys.HUMANS_REID).read_text())
    assert [(c.frame_a, c.frame_b) for c in reid.shot_changes] == [(image_name("s1", 1), image_name("s2", 2))]


# ----------------------------------------------------------------------------- the generated room, from the CLI
def test_cli_humans_with_cameras_missing_for_some_frames(body, tmp_path):
    """`sitcoms3d run EP --stages humans --cameras cameras.json` on the generated room, with the last shot's
    cameras and one frame of the middle shot left out of cameras.json: every frame has its people. The first
    shot's camera has a barrel lens (the keypoints are where that lens puts the joints): its fits reproject
    onto the undistorted keypoints."""
    from shared.synthetic import SyntheticEpisodeConfig, generate_episode

    ep = generate_episode(tmp_path / "episode", SyntheticEpisodeConfig(seed=3, n_shots=3, frames_per_shot=2,
                                                                       width=320, height=240))
    truth = random_bodies(body, 2, seed=5, spread=0.5)
    people_at = {o.image_name: {p.person_id: p for p in o.people} for o in ep.occluders}
    from services.humans.cameras import Camera

    lens = [-0.3, 0.05, 0.0, 0.0, 0.0]
    frames = [f.model_copy(update={"distortion": LensDistortion.model_validate(lens)}) if f.shot == "shot00" else f
              for f in ep.cameras.frames]
    for f in frames:  # anny bodies where the room's people stand, seen by the true cameras
        params = truth.detach()
        params.transl = torch.tensor([[people_at[f.image_name][i].x, people_at[f.image_name][i].y, 0.95]
                                      for i in (0, 1)], dtype=params.transl.dtype)
        joints = body(params).joints.double().numpy()
        cam = Camera.from_frame(f)
        people = [openpose_person(cam, joints[i]) for i in (0, 1)]
        if f.distortion is not None:  # through the lens: OpenCV's own projection with the distortion
            for i, person in enumerate(people):
                kp = np.asarray(person["pose_keypoints_2d"]).reshape(-1, 3)
                lensed, _ = cv2.projectPoints(cam.to_camera(joints[i]), np.zeros(3), np.zeros(3), cam.K, np.array(lens))
                body25 = skeleton.to_body25(lensed.reshape(-1, 2), np.ones(len(joints[i])))[0]
                kp[:, :2] = np.where(kp[:, 2:] > 0, body25, 0.0)
                person["pose_keypoints_2d"] = kp.reshape(-1).tolist()
        path = ep.root / "openpose" / f"{Path(f.image_name).with_suffix('')}_keypoints.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"people": people}))
    lost = {frames[3].image_name, frames[4].image_name, frames[5].image_name}
    known = CamerasFile(frames=[f for f in frames if f.image_name not in {frames[4].image_name, frames[5].image_name}]
                        + [unregistered(frames[3])])
    cams = tmp_path / "cameras.json"
    cams.write_text(known.to_json())
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "services.cli.main", "run", str(ep.root), "--out", str(out), "--stages",
                        "humans", "--cameras", str(cams), "--quiet", "--options",
                        json.dumps({"preset": "quick", "humans": {"keypoints": "openpose"}})],
                       cwd=REPO_ROOT, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    doc = HumansFile.model_validate_json((out / keys.HUMANS).read_text())
    assert len(doc.frames) == 6 and all(len(f.people) == 2 for f in doc.frames)
    for f in doc.frames:
        assert f.calibrated is (f.image_name not in lost) and f.focal_px > 0
    assert {f.focal_source for f in doc.frames if f.image_name in lost} == {"shot", "default_fov"}
    # The lensed shot's first frame (monocular fits, people well inside the image; its last frame is the shot
    # change, where the next shot sees one person cut by the border): the fitted joints, through the pinhole
    # camera, land on the keypoints with the lens taken out (OpenCV's undistortPoints), not on the raw ones.
    first = frames[0]
    cam = Camera.from_frame(first)
    for p in doc.frame(first.image_name).people:
        kp = np.asarray(p.keypoints)
        seen = kp[:, 2] > 0
        pinhole = cv2.undistortPoints(kp[seen, None, :2], cam.K, np.array(lens), P=cam.K).reshape(-1, 2)
        fitted = cam.project(np.asarray(p.joints_world))[seen]
        to_pinhole = np.linalg.norm(fitted - pinhole, axis=1).mean()
        to_raw = np.linalg.norm(fitted - kp[seen, :2], axis=1).mean()
        assert to_pinhole < 3.0 and to_pinhole < 0.5 * to_raw, (p.detection, to_pinhole, to_raw)
