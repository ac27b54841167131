"""The episode scorer on results with known answers: the truth itself, moved into another world by a
similarity, with known errors added, must score exactly those errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from evaluation.episode import score_episode
from shared.contracts.cameras import CamerasFile
from shared.contracts.humans import (BodyParameters, FrameHumans, HumansFile, PeopleFile, Person, PersonFit,
                                     ReidFile, ReidMatch, ShotChange, WorldScale)
from shared.contracts.keypoints import KeypointFrame, KeypointsFile, PersonKeypoints
from shared.geometry.similarity import Similarity
from shared.synthetic.sitcom import SitcomEpisode

# SfM world = S^-1(truth world): any similarity; the scorer must undo it
S = Similarity(scale=2.5, rotation=Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix(), translation=np.array([1.0, -2.0, 0.5]))
SHIFT_M = np.array([0.10, 0.0, 0.0])  # every fitted body 10 cm off along truth x: top-down pelvis error 10 cm
HEIGHT_OFF_M = 0.02
SCALE_OFF = 1.1  # the stage's metres per unit over the true one


def _to_sfm(points: np.ndarray) -> np.ndarray:
    return (np.asarray(points) - S.translation) @ S.rotation / S.scale


def _write_result(episode: SitcomEpisode, out: Path, swap_first_change: bool) -> dict:
    truth = episode.truth
    frames = []
    for f in truth.cameras.frames:
        c2w = np.asarray(f.camtoworld)
        est = np.eye(4)
        est[:3, :3] = S.rotation.T @ c2w[:3, :3]
        est[:3, 3] = _to_sfm(c2w[:3, 3])
        frames.append(f.model_copy(update={"camtoworld": est.tolist()}))
    (out / "humans").mkdir(parents=True)
    (out / "cameras.json").write_text(CamerasFile(frames=frames).to_json())
    kp_frames, h_frames, detections = [], [], {}
    for frame in truth.frames:
        people = [p for p in frame.people if sum(p.joint_visible) >= 4 and p.box is not None]
        detections[frame.image_name] = [p.actor_id for p in people]
        kps, fits = [], []
        for d, p in enumerate(people):
            vis = np.asarray(p.joint_visible, float)
            xy = np.asarray(p.joints_px) * vis[:, None]
            kps.append(PersonKeypoints(joints=xy.tolist(), confidence=vis.tolist(), box=p.box, score=1.0, index=d))
            fits.append(PersonFit(
                track_id=p.actor_id, detection=d, box=p.box, keypoints=np.c_[xy, vis].tolist(),
                params=BodyParameters(orient=[0, 0, 0], transl=[0, 0, 0], pose=[[0, 0, 0]], shape=[0.5] * 6),
                joints_world=_to_sfm(np.asarray(p.joints_world) + SHIFT_M).tolist(),
                joints_camera=np.asarray(p.joints_world).tolist(), height_m=1.7, reprojection_error_px=0.0,
                cost=0.0, method="monocular", shape_from="free"))
        kp_frames.append(KeypointFrame(image=frame.image_name, people=kps))
        h_frames.append(FrameHumans(image_name=frame.image_name, shot=frame.shot, time_s=frame.time_s, people=fits))
    (out / "humans" / "keypoints.json").write_text(KeypointsFile(source="detect", frames=kp_frames).model_dump_json(by_alias=True))
    (out / "humans" / "humans.json").write_text(HumansFile(
        body_model="anny", joint_names=truth.joint_names, pose_bones=truth.pose_bones, shape_names=truth.shape_names,
        structure_term=False, frames=h_frames).model_dump_json(by_alias=True))
    changes, expected_pairs, wrong = [], 0, 0
    for ci, change in enumerate(truth.shot_changes):
        a, b = detections[change.frame_a], detections[change.frame_b]
        matches = [ReidMatch(detection_a=i, detection_b=b.index(actor), cost=0.0, track_id=actor)
                   for i, actor in enumerate(a) if actor in b]
        expected_pairs += len(matches)
        others = [i for i, actor in enumerate(a) if matches and actor != b[matches[0].detection_b]]
        if swap_first_change and not wrong and others:  # the first match a cut allows: the wrong person of A
            matches[0] = matches[0].model_copy(update={"detection_a": others[0]})
            wrong = 1
        changes.append(ShotChange(frame_a=change.frame_a, frame_b=change.frame_b, shot_a=change.shot_a,
                                  shot_b=change.shot_b, cost=[], matches=matches, unmatched_a=[], unmatched_b=[],
                                  seconds=0.0))
    (out / "humans" / "reid.json").write_text(ReidFile(mode="calibrated", threshold=0.1, shot_changes=changes)
                                              .model_dump_json(by_alias=True))
    people = [Person(track_id=a.actor_id, frames=1, first_frame="", last_frame="", shots=[],
                     height_m=a.height_m + HEIGHT_OFF_M, height_source="shot_change", shape=None,
                     shot_changes_matched=1) for a in truth.actors]
    scale = WorldScale(metres_per_unit=SCALE_OFF * S.scale, source="shot_changes")
    (out / "humans" / "people.json").write_text(PeopleFile(people=people, world_scale=scale).model_dump_json(by_alias=True))
    return {"pairs": expected_pairs, "wrong": wrong}


@pytest.mark.parametrize("swap", [False, True])
def test_scores_known_errors_exactly(episode: SitcomEpisode, tmp_path: Path, swap: bool) -> None:
    made = _write_result(episode, tmp_path, swap)
    assert made["wrong"] == (1 if swap else 0)
    score = score_episode(tmp_path, episode.truth, episode.truth_path.parent)
    c = score.cameras
    assert c.registered == c.frames == len(episode.truth.frames)
    assert c.median_rotation_deg < 1e-4 and c.median_centre_error_m < 1e-6 and c.median_focal_error_pct < 1e-9
    assert c.scale_truth_per_sfm == pytest.approx(S.scale)
    d = score.detections
    assert d.detected == d.true_people > 0 and d.false_detections == 0 and d.pck_at_0_5 == pytest.approx(1.0)
    people = score.people[0]
    assert people.method == "all" and people.matched == people.fits > 0
    assert people.mpjpe_mm == pytest.approx(100.0, abs=1e-3)
    assert people.pelvis_top_down_error_cm == pytest.approx(10.0, abs=1e-4)
    assert people.pa_mpjpe_mm < 1e-3 and people.root_relative_mpjpe_mm < 1e-3
    r = score.reid
    assert r.true_pairs == made["pairs"] > 0 and r.predicted_pairs == made["pairs"]
    assert r.precision == pytest.approx((made["pairs"] - made["wrong"]) / made["pairs"])
    assert r.recall == pytest.approx(r.precision)
    h = score.heights
    assert h.tracks == len(episode.truth.actors) and h.median_abs_error_cm_shot_change == pytest.approx(2.0, abs=1e-4)
    true = np.array([a.height_m for a in episode.truth.actors])
    fitted = true + HEIGHT_OFF_M
    assert h.median_abs_error_cm_shot_change_true_scale == pytest.approx(
        float(np.median(100 * np.abs(fitted / SCALE_OFF - true))), abs=1e-4)
    assert h.median_relative_error_pct_shot_change == pytest.approx(
        float(np.median(100 * np.abs(fitted / np.median(fitted) / (true / np.median(true)) - 1))), abs=1e-4)
